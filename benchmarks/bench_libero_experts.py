"""How often the scripted LIBERO experts succeed, and what a demonstration costs to record (docs/libero.md).

    .venv-libero/bin/python benchmarks/bench_libero_experts.py [--episodes 10] [--suites libero_object,libero_spatial]
        [--collect 3] [--out runs/libero-experts]
    .venv-libero/bin/python benchmarks/bench_libero_experts.py --suites libero_goal --episodes 10 --collect 0
    .venv-libero/bin/python benchmarks/bench_libero_experts.py --suites libero_10 --episodes 10 --collect 0

Runs in the LIBERO venv (``make env-libero``), one simulator process (this one) at a time. For each suite it runs the
client's ``eval --policy expert`` on every task: the eval's protocol exactly (episode i from the task's shipped init
state i, seeded 7 * 1000 + i, 10 settle steps, the suite's max steps, success as the env reports it), no noise and no
frames (the expert reads the simulator's state). ``--episodes`` per task: the first init states. Then it collects
``--collect`` noisy demonstrations of each suite's task 0 at 64 px with both cameras (``collect``'s defaults) and
reports their cost. Resumable (the eval's log and the collection's files are kept under ``--out``). Prints a table and
writes ``benchmarks/results/libero_experts.json``, or, for ``--suites libero_goal`` alone,
``benchmarks/results/libero_experts_goal.json`` (LIBERO-Goal's tasks: drawers, the stove's knob, a push and
pick-and-place onto fixtures; their collection is not timed here), or, for ``--suites libero_10`` alone,
``benchmarks/results/libero_experts_10.json`` (LIBERO-10's two-step tasks). The eval runs one task at a time: a task
whose goal the expert refuses (``ExpertError``, at the task's first episode) is recorded with the refusal, 0 of its
episodes, and the other tasks go on.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_libero_step import _machine

from himem.envclients import libero as L
from himem.envclients.libero_expert import ExpertError

ROOT = Path(__file__).resolve().parents[1]
SUITES = ("libero_object", "libero_spatial")
RESULTS = ROOT / "benchmarks" / "results"
OWN_RESULT = {"libero_goal": "libero_experts_goal.json", "libero_10": "libero_experts_10.json"}  # a suite run alone


def per_task(log: Path, suite: str, names: list[str], episodes: int, refused: dict[int, str] | None = None) -> dict[str, dict]:
    """Per task of ``suite``: episodes, successes, rate, mean steps (all episodes, and the successful ones); a task in
    ``refused`` (task -> the expert's refusal): its episodes all failed, unrun, with the refusal."""
    refused = refused or {}
    rows: dict[tuple[int, int], dict] = {}
    for line in log.read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue  # a line cut by a kill: its episode ran again
        if r["suite"] == suite and r["episode"] < episodes:
            rows[(r["task"], r["episode"])] = r
    out = {}
    for i, name in enumerate(names):
        if i in refused:
            out[name] = {"task": i, "episodes": episodes, "successes": 0, "rate": 0.0, "mean_steps": None,
                         "mean_steps_success": None, "max_steps": L.MAX_STEPS[suite], "wall_seconds": 0.0,
                         "failed_episodes": list(range(episodes)), "refused": refused[i]}
            continue
        rs = [rows[(i, e)] for e in range(episodes) if (i, e) in rows]
        if len(rs) < episodes:
            raise SystemExit(f"{log}: {suite} task {i} has {len(rs)} of {episodes} episodes; re-run to finish them")
        ok = [r for r in rs if r["success"]]
        out[name] = {"task": i, "episodes": len(rs), "successes": len(ok), "rate": len(ok) / len(rs),
                     "mean_steps": float(np.mean([r["steps"] for r in rs])),
                     "mean_steps_success": float(np.mean([r["steps"] for r in ok])) if ok else None,
                     "max_steps": rs[0]["max_steps"], "wall_seconds": float(sum(r["seconds"] for r in rs)),
                     "failed_episodes": [r["episode"] for r in rs if not r["success"]]}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10, help="episodes per task (init states 0..N-1)")
    ap.add_argument("--suites", default=",".join(SUITES))
    ap.add_argument("--collect", type=int, default=3, help="demonstrations of each suite's task 0 to time (0: none)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "libero-experts", help="the runs' logs and files")
    ap.add_argument("--result", type=Path, default=None,
                    help="default: benchmarks/results/libero_experts.json (libero_experts_goal.json for libero_goal "
                         "alone, libero_experts_10.json for libero_10 alone)")
    args = ap.parse_args(argv)
    suites = [L.parse_suite(x.strip()) for x in args.suites.split(",") if x.strip()]
    if args.result is None:
        args.result = RESULTS / (OWN_RESULT.get(suites[0], "libero_experts.json") if len(suites) == 1 else "libero_experts.json")
    for suite in suites:
        if args.collect and suite in OWN_RESULT:
            raise SystemExit(f"--collect: this script times the collection of LIBERO-Object and LIBERO-Spatial only; give --collect 0 with {suite}")
    machine = _machine()
    t_all = time.time()
    result = {"what": "scripted-expert success under the eval's protocol (eval --policy expert) and the cost of "
                      "recording its demonstrations (collect)",
              "protocol": f"episode i from shipped init state i, seed {L.EVAL_SEED}*1000+i, {L.SETTLE_STEPS} settle steps, "
                          "the suite's max steps, success = the env's done; no noise, no frames",
              "config": {"episodes_per_task": args.episodes, "suites": suites, "collect_episodes": args.collect},
              "machine": machine, "suites": {}, "collection": {}}
    for suite in suites:
        out = args.out / "eval" / suite
        log_path = out / "episodes.jsonl"
        before = len(L.read_done(log_path))
        c0, w0 = time.process_time(), time.time()
        names = L.Suite(suite).names
        refused: dict[int, str] = {}
        for i in range(len(names)):  # one task at a time, so that a refused task leaves the others to run
            try:
                log = L.evaluate("expert", suite, str(i), args.episodes, out, videos=0, progress=True)
            except ExpertError as e:
                refused[i] = str(e)
                print(f"\n[{suite} task {i}] refused: {e}", file=sys.stderr)
        log = out / "episodes.jsonl"
        cpu, wall = time.process_time() - c0, time.time() - w0
        # every invocation's CPU, so a resumed measurement reports what all its episodes cost
        ledger = out / "runs.json"
        runs = json.loads(ledger.read_text()) if ledger.exists() else []
        if len(L.read_done(log_path)) > before:
            runs.append({"episodes_before": before, "episodes_after": len(L.read_done(log_path)), "cpu_seconds": cpu,
                         "wall_seconds": wall, "load_avg": machine["load_avg_start"]})
            tmp = ledger.with_name(".runs.json.tmp")
            tmp.write_text(json.dumps(runs, indent=2))
            os.replace(tmp, ledger)
        tasks = per_task(log, suite, names, args.episodes, refused)
        n = sum(t["episodes"] for t in tasks.values())
        k = sum(t["successes"] for t in tasks.values())
        result["suites"][suite] = {"tasks": tasks, "episodes": n, "successes": k, "rate": k / n,
                                   "min_task_rate": min(t["rate"] for t in tasks.values()),
                                   "cpu_seconds": sum(r["cpu_seconds"] for r in runs),
                                   "wall_seconds": sum(r["wall_seconds"] for r in runs), "runs": runs}
        if args.collect:
            d = args.out / "collect" / suite
            summary = L.collect(suite, "0", args.collect, d, size=64, progress=True)
            t = next(iter(summary["tasks"].values()))
            files = sorted((d / names[0]).glob("[0-9]*.npz"))
            T = [int(np.load(f)["action"].shape[0]) for f in files]
            result["collection"][suite] = {
                "task": names[0], "size": 64, "cameras": list(L.CAMERAS), "noise": summary["noise"],
                "noise_prob": summary["noise_prob"], "settle": summary["settle"], "episodes": t["episodes"],
                "attempts": t["attempts"], "cpu_seconds_per_attempt": t["cpu_seconds_per_attempt"],
                "wall_seconds_per_attempt": t["wall_seconds"] / max(t["attempts"], 1),
                "mean_recorded_steps": float(np.mean(T)) if T else None,
                "cpu_ms_per_recorded_step": 1e3 * t["cpu_seconds"] / max(sum(T), 1),
                "mb_per_episode": float(np.mean([f.stat().st_size for f in files])) / 2 ** 20 if files else None}
    machine["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    result["seconds"] = time.time() - t_all
    args.result.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.result.with_name(f".{args.result.name}.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, args.result)
    for suite, r in result["suites"].items():
        print(f"\n{suite}: {r['successes']}/{r['episodes']} ({100 * r['rate']:.0f}%), {r['cpu_seconds']:.0f} s CPU")
        print("| task | episodes | successes | rate | mean steps |\n|---|---:|---:|---:|---:|")
        for name, t in r["tasks"].items():
            steps = "refused" if t.get("refused") else f"{t['mean_steps']:.0f}"
            print(f"| {t['task']}: {name} | {t['episodes']} | {t['successes']} | {100 * t['rate']:.0f}% | {steps} |")
    for suite, c in result["collection"].items():
        print(f"collect {suite} task 0 at 64 px: {c['cpu_seconds_per_attempt']:.1f} s CPU per attempt, "
              f"{c['mean_recorded_steps']:.0f} steps, {c['mb_per_episode']:.2f} MB")
    print(args.result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
