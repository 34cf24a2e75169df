"""Kill -9 at random points of the whole chain, resume, and compare with an uninterrupted run (issue 27).

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python benchmarks/bench_kill_resume.py [--runs 10] [--seed 0]
        [--stages collect,flow,stage1,latents,stage2,stage3,eval] [--last-stage eval] [--out FILE]

One tiny experiment on a suite task, every command the real CLI in its own process, in the order a user runs them::

    collect   himem collect --task T --episodes N --out store --image-size S --workers 2
    flow      himem flow --store store --run run --preset tiny
    stage1    himem train --stage 1 --run run --preset tiny --store store data.image_size=S train1.steps=.. save_every=..
    latents   himem extract-latents --run run
    stage2    himem train --stage 2 ...   (discovery, unfolding into run/skills, latent-policy pretraining)
    stage3    himem train --stage 3 ...
    eval      himem eval --policy run/stage3 --task T --episodes E --trace --out eval.json

1. The chain runs once uninterrupted: the reference, and each command's wall time. By default a second uninterrupted
   chain (the control, run 0) is compared with it too, so a difference in a killed run cannot be the chain's own
   nondeterminism.
2. Each of ``--runs`` runs picks a stage (every stage of ``--stages`` once, in a seeded random order, then seeded
   random picks) and a delay drawn uniformly from ``--window`` (fractions of that command's reference wall time).
   It runs the chain from scratch up to that stage, starts the stage's command in its own session, SIGKILLs the whole
   process group after the delay (collect's and eval's worker processes included), then re-runs the same command
   the way a user resumes it (``collect --append``, ``train --resume``; flow, extract-latents and eval are re-run as
   they are: they skip finished work or start over) and the rest of the chain. A command that ends before its kill
   (the machine was faster than in the reference) is started again from a copy of the state before it, with a delay
   drawn from the time it took, up to 3 times. Each command spends about 2 s importing before it writes anything,
   so the window starts at 0.2; the notes say what the kill left on disk (checkpoints, episodes, files).
3. Every artifact is compared with the reference: the store's episodes (key + content hash, in index order), the
   fingerprint, stats.json and the collection summary's content fields; every flow-cache array; every retained
   checkpoint of every stage (each safetensors tensor bit for bit: weights, optimizer, RNG, artifacts; config.json,
   train_state.json, norm_stats.json verbatim; which checkpoints are kept and LATEST); every latent and skill-label
   tensor and the manifests; the eval JSON's per-episode seed, success, length, failure reason and memory trace.
   Every run works in the same directory (WORK), so paths recorded in the artifacts are equal and compared verbatim,
   and every command runs a copy of src/himem taken at the start (``--no-snapshot``: the working tree as it is), so
   edits made in the tree meanwhile cannot mix two versions of the code into one comparison.
   "Nothing lost": the store holds the requested episodes and ``EpisodeStore.check()`` finds no problem, after
   ``clean_tmp`` (``himem store clean``) no temporary directory is left in it, every cache and label set covers every
   episode, every stage ends at its configured step and the eval has every episode. Other temporary files left
   in the run (a checkpoint or cache file a kill cut short) are listed in the notes.

Prints a table and a summary line, writes JSON (atomically) with the config, the machine and every run; the exit
status is 1 if any run failed to resume, differs from the reference or lost anything.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
STAGES = ("collect", "flow", "stage1", "latents", "stage2", "stage3", "eval")
TRAIN_DIRS = {"stage1": ("stage1",), "stage2": ("stage2/discovery", "stage2"), "stage3": ("stage3",)}
EVAL_DROP = ("seconds", "latency_ms")  # per-episode fields that are timings, not results


# ---- the chain ---------------------------------------------------------------------------------------------------
def commands(a: argparse.Namespace) -> dict[str, list[str]]:
    """The CLI command of each stage (run with cwd = WORK; every path relative)."""
    py = [sys.executable, "-m", "himem.cli.main"]
    train = [f"data.image_size={a.image_size}"]
    ev = str(a.eval_episodes)
    return {
        "collect": [*py, "collect", "--task", a.task, "--episodes", str(a.episodes), "--out", "store", "--workers",
                    str(a.workers), "--image-size", str(a.image_size)],
        "flow": [*py, "flow", "--store", "store", "--run", "run", "--preset", "tiny", "--no-progress"],
        "stage1": [*py, "train", "--stage", "1", "--run", "run", "--preset", "tiny", "--store", "store", *train,
                   f"train1.steps={a.steps}", f"train1.save_every={a.save_every}"],
        "latents": [*py, "extract-latents", "--run", "run", "--no-progress"],
        "stage2": [*py, "train", "--stage", "2", "--run", "run", "--preset", "tiny", "--store", "store", *train,
                   f"train2.steps={a.steps}", f"train2.save_every={a.save_every}", f"skills.steps={a.skill_steps}"],
        "stage3": [*py, "train", "--stage", "3", "--run", "run", "--preset", "tiny", "--store", "store", *train,
                   f"train3.steps={a.steps}", f"train3.save_every={a.save_every}"],
        "eval": [*py, "eval", "--policy", "run/stage3", "--task", a.task, "--episodes", ev, "--workers", str(a.workers),
                 "--trace", "--no-progress", "--out", "eval.json"],
    }


# how a user resumes each command after a kill (read from each command's source: collect refuses an existing store
# without --append and then continues after its last stored seed; train continues from the newest intact checkpoint
# with --resume; flow and extract-latents skip the episodes already done; eval has no state and starts over)
MAX_TRIES = 3  # starts of the killed command per run when it ends before the kill

RESUME_FLAGS = {"collect": ["--append"], "stage1": ["--resume"], "stage2": ["--resume"], "stage3": ["--resume"]}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    env["OMP_NUM_THREADS"] = env.get("OMP_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_cmd(cmd: list[str], work: Path, log: Path) -> tuple[int, float]:
    """(exit status, wall seconds) of one command, its output appended to ``log``."""
    t0 = time.perf_counter()
    with open(log, "ab") as f:
        f.write(f"\n$ himem {' '.join(cmd[3:])}\n".encode())
        f.flush()
        rc = subprocess.run(cmd, cwd=work, stdout=f, stderr=subprocess.STDOUT, env=_env(), check=False).returncode
    return rc, time.perf_counter() - t0


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:  # a member we cannot signal: still there
        return True


def run_killed(cmd: list[str], work: Path, log: Path, delay: float) -> dict:
    """Start ``cmd`` in its own session, SIGKILL its process group after ``delay`` seconds (unless it ended first)."""
    with open(log, "ab") as f:
        f.write(f"\n$ himem {' '.join(cmd[3:])}   # SIGKILL after {delay:.2f} s\n".encode())
        f.flush()
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, cwd=work, stdout=f, stderr=subprocess.STDOUT, env=_env(), start_new_session=True)
        try:
            rc = p.wait(timeout=delay)
            return {"killed": False, "rc": rc, "at_s": round(time.perf_counter() - t0, 3)}
        except subprocess.TimeoutExpired:
            pass
        at = time.perf_counter() - t0
        os.killpg(p.pid, signal.SIGKILL)  # the command and every process it started (spawn workers share its group)
        rc = p.wait()
        deadline = time.time() + 30
        while _group_alive(p.pid) and time.time() < deadline:  # orphaned workers: reaped by init once dead
            time.sleep(0.05)
        gone = not _group_alive(p.pid)
        f.write(f"\n# killed (rc {rc}) at {at:.2f} s; process group {'gone' if gone else 'STILL ALIVE'}\n".encode())
    return {"killed": True, "rc": rc, "at_s": round(at, 3), "group_gone": gone}


# ---- what is on disk ---------------------------------------------------------------------------------------------
def _digest(*parts: bytes) -> str:
    h = hashlib.blake2b(digest_size=16)
    for p in parts:
        h.update(len(p).to_bytes(8, "little"))
        h.update(p)
    return h.hexdigest()


def _array_digest(x) -> str:
    import numpy as np

    x = np.ascontiguousarray(x)
    return _digest(str(x.dtype).encode(), str(x.shape).encode(), x.tobytes())


def _tensor_digest(t) -> str:
    t = t.detach().cpu().contiguous()
    raw = t.reshape(-1).view(__import__("torch").uint8).numpy().tobytes() if t.numel() else b""
    return _digest(str(t.dtype).encode(), str(tuple(t.shape)).encode(), raw)


def _safetensors(path: Path, prefix: str, out: dict) -> None:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        out[f"{prefix}:metadata"] = _digest(json.dumps(f.metadata() or {}, sort_keys=True).encode())
        for k in sorted(f.keys()):
            out[f"{prefix}:{k}"] = _tensor_digest(f.get_tensor(k))


def _json_file(path: Path, out: dict, key: str, drop: tuple[str, ...] = ()) -> None:
    if path.exists():
        d = json.loads(path.read_text())
        if isinstance(d, dict):
            d = {k: v for k, v in d.items() if k not in drop}
        out[key] = _digest(json.dumps(d, sort_keys=True).encode())


def artifacts(work: Path, last: str) -> dict[str, dict[str, str]]:
    """{stage: {item: digest}} of everything the chain up to ``last`` wrote (see the module docstring)."""
    import numpy as np

    from himem.data.store import EpisodeStore

    done = STAGES[: STAGES.index(last) + 1]
    run, out = work / "run", {s: {} for s in done}
    s = EpisodeStore(work / "store")
    c = out["collect"]
    for i in s.episode_indices():
        inf = s.info(i)
        c[f"episode {i}"] = _digest(str(inf.key).encode(), inf.content_hash.encode())
    c["fingerprint"] = s.fingerprint()
    for name in ("store.json", "stats.json"):
        _json_file(work / "store" / name, c, name)
    summ = json.loads((work / "store" / "summary.json").read_text()) if (work / "store" / "summary.json").exists() else {}
    for k in ("episodes_stored", "seeds_stored", "expert_success_rate", "failures", "mean_episode_length", "attempts_total"):
        c[f"summary.{k}"] = _digest(json.dumps(summ.get(k), sort_keys=True).encode())
    if "flow" in out:
        for p in sorted((run / "flow").glob("[0-9]*.npz")):
            with np.load(p) as z:
                for k in sorted(z.files):
                    out["flow"][f"{p.name}:{k}"] = _array_digest(z[k])
        _json_file(run / "flow" / "manifest.json", out["flow"], "manifest.json")
    for stage, dirs in TRAIN_DIRS.items():
        if stage not in out:
            continue
        for d in dirs:
            ck = run / d / "checkpoints"
            kept = sorted(p.name for p in ck.glob("step_*") if p.is_dir())
            out[stage][f"{d}: checkpoints kept"] = _digest(json.dumps(kept).encode())
            out[stage][f"{d}: LATEST"] = _digest((ck / "LATEST").read_bytes() if (ck / "LATEST").exists() else b"")
            for name in kept:
                for f in sorted((ck / name).glob("*.safetensors")):
                    _safetensors(f, f"{d}/{name}/{f.name}", out[stage])
                for f in ("config.json", "train_state.json", "norm_stats.json"):
                    _json_file(ck / name / f, out[stage], f"{d}/{name}/{f}")
            _json_file(run / d / "val_metrics.json", out[stage], f"{d}/val_metrics.json")
    for stage, sub in (("latents", "latents"), ("stage2", "skills")):
        if stage in out:
            for f in sorted((run / sub).glob("[0-9]*.safetensors")):
                _safetensors(f, f"{sub}/{f.name}", out[stage])
            _json_file(run / sub / "manifest.json", out[stage], f"{sub}/manifest.json")
    if "eval" in out:
        p = work / "eval.json"
        res = json.loads(p.read_text()) if p.exists() else {}
        for ep in res.get("per_episode", []):
            out["eval"][f"seed {ep['seed']}"] = _digest(json.dumps({k: v for k, v in ep.items() if k not in EVAL_DROP}, sort_keys=True).encode())
        out["eval"]["episodes"] = _digest(json.dumps([res.get("episodes"), res.get("successes"), res.get("seeds")]).encode())
    return out


def differences(ref: dict, got: dict) -> dict[str, list[str]]:
    """{stage: items that differ or exist on one side only} (empty when everything is equal)."""
    diff = {}
    for stage, items in ref.items():
        g = got.get(stage, {})
        bad = sorted(k for k in set(items) | set(g) if items.get(k) != g.get(k))
        if bad:
            diff[stage] = bad
    return diff


def disk_state(stage: str, work: Path) -> str:
    """What the killed command had left on disk (one phrase), e.g. 'checkpoints stage1: step_000006, step_000009'."""
    run = work / "run"
    if stage == "collect":
        eps = work / "store" / "episodes"
        done = sum(1 for p in eps.iterdir() if p.name.isdigit()) if eps.is_dir() else 0
        tmp = sum(1 for p in eps.glob(".tmp-*") if p.is_dir()) if eps.is_dir() else 0
        return f"{done} episodes committed, {tmp} unfinished" if (work / "store" / "store.json").exists() else "no store yet"
    if stage in ("flow", "latents"):
        d = run / stage
        n = len(list(d.glob("[0-9]*.*"))) if d.is_dir() else 0
        return f"{n} {stage} files, manifest {'written' if (d / 'manifest.json').exists() else 'not written'}"
    if stage == "eval":
        return "eval.json " + ("written" if (work / "eval.json").exists() else "not written")
    parts = []
    for d in TRAIN_DIRS[stage]:
        ck = run / d / "checkpoints"
        kept = sorted(p.name.replace("step_0000", "") for p in ck.glob("step_*")) if ck.is_dir() else []
        parts.append(f"{d} ckpts [{','.join(kept) or '-'}]")
    if stage == "stage2":
        parts.append(f"skills {'written' if (run / 'skills' / 'manifest.json').exists() else 'not written'}")
    return "; ".join(parts)


def leftovers(work: Path) -> list[str]:
    """Temporary files and directories anywhere in WORK (relative paths)."""
    return sorted(str(p.relative_to(work)) for p in work.rglob("*") if ".tmp" in p.name)


def lost(a: argparse.Namespace, work: Path, last: str) -> tuple[list[str], list[str]]:
    """(what was lost or damaged, leftover temporary files): the "nothing lost" checks of the module docstring."""
    from himem.data.store import EpisodeStore

    done, bad = STAGES[: STAGES.index(last) + 1], []
    s = EpisodeStore(work / "store")
    removed = s.clean_tmp()  # what `himem store clean` does
    n = len(s.episode_indices())
    if n != a.episodes:
        bad.append(f"store holds {n} episodes, {a.episodes} requested")
    bad += [f"store check: {p}" for p in s.check()]
    if s.damaged_episodes():
        bad.append(f"damaged episode directories {s.damaged_episodes()}")
    tmp_left = [p.name for p in (work / "store" / "episodes").glob(".tmp-*")]
    if tmp_left:
        bad.append(f"store clean left {tmp_left}")
    eps = s.episode_indices()
    run = work / "run"
    for stage, sub in (("flow", "flow"), ("latents", "latents"), ("stage2", "skills")):
        if stage in done:
            m = run / sub / "manifest.json"
            if not m.exists() or json.loads(m.read_text()).get("episodes") != eps:
                bad.append(f"{sub} does not cover the store's episodes")
    for stage, dirs in TRAIN_DIRS.items():
        if stage in done:
            for d in dirs:
                want = a.skill_steps if d == "stage2/discovery" else a.steps
                lp = run / d / "checkpoints" / "LATEST"
                got = lp.read_text().strip() if lp.exists() else ""
                if got != f"step_{want:06d}":
                    bad.append(f"{d}: LATEST is {got or 'missing'}, expected step_{want:06d}")
    if "eval" in done:
        p = work / "eval.json"
        k = len(json.loads(p.read_text()).get("per_episode", [])) if p.exists() else 0
        if k != a.eval_episodes:
            bad.append(f"eval.json has {k} episodes, {a.eval_episodes} requested")
    junk = leftovers(work)
    if removed:
        junk = [f"(store clean removed {removed} unfinished episode directories)"] + junk
    return bad, junk


# ---- one run -----------------------------------------------------------------------------------------------------
def chain(a, cmds, work: Path, log: Path, last: str, kill: tuple | None = None) -> dict:
    """Run the chain in a fresh WORK up to ``last``; ``kill`` = (stage, delay, rng, (lo, hi)): kill that stage once, then
    resume it. A command that ends before its kill is started again from the state before it (a copy taken then),
    with a delay drawn from the time it took, at most MAX_TRIES times."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    rec: dict = {"seconds": {}, "ok": True, "failed": None}
    for stage in STAGES[: STAGES.index(last) + 1]:
        cmd = cmds[stage]
        if kill is not None and kill[0] == stage:
            pre = work.with_name(work.name + "-before-kill")
            if pre.exists():
                shutil.rmtree(pre)
            shutil.copytree(work, pre, symlinks=True)
            delay, tries = kill[1], []
            for attempt in range(1, MAX_TRIES + 1):
                k = run_killed(cmd, work, log, delay)
                k["on_disk"], k["attempt"] = disk_state(stage, work), attempt
                if k["killed"] or attempt == MAX_TRIES:
                    break
                # it ended before the kill (this machine was faster than in the reference): start the stage over from
                # the state before it and kill it within the time it took this time
                tries.append({"delay_s": delay, "ended_at_s": k["at_s"]})
                shutil.rmtree(work)
                shutil.copytree(pre, work, symlinks=True)
                delay = round(k["at_s"] * kill[2].uniform(*kill[3]), 3)
            shutil.rmtree(pre)
            k["ended_first"] = tries
            rec["kill"] = k
            cmd = cmd + RESUME_FLAGS.get(stage, [])
            rec["resume_command"] = " ".join(["himem", *cmd[3:]])
        rc, sec = run_cmd(cmd, work, log)
        rec["seconds"][stage] = round(sec, 2)
        if rc != 0:
            rec["ok"], rec["failed"] = False, f"{stage} exited {rc}"
            break
    return rec


def pick_stages(rng: random.Random, stages: list[str], n: int) -> list[str]:
    """Every stage once in a random order (as far as ``n`` reaches), then random picks."""
    first = list(stages)
    rng.shuffle(first)
    return (first + [rng.choice(stages) for _ in range(max(0, n - len(first)))])[:n]


def snapshot_source(base: Path) -> dict:
    """Copy src/himem under BASE and run every command (and this process's himem imports) from the copy.

    The working tree may change while the bench runs (others edit and commit in it); with a copy, the reference and
    every run execute the same code. Returns what the copy was taken from.
    """
    src = ROOT.parent / "src"
    snap = base / "src"
    shutil.copytree(src / "himem", snap / "himem", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    h = hashlib.blake2b(digest_size=16)
    for p in sorted((snap / "himem").rglob("*.py")):
        h.update(str(p.relative_to(snap)).encode() + b"\0" + p.read_bytes())
    os.environ["PYTHONPATH"] = os.pathsep.join(x for x in (str(snap), os.environ.get("PYTHONPATH", "")) if x)
    sys.path.insert(0, str(snap))
    try:
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "src"], cwd=ROOT.parent, capture_output=True,
                               text=True, check=False).stdout.split("\n")
    except OSError:
        dirty = []
    return {"snapshot": True, "digest": h.hexdigest(), "uncommitted_in_src": [x for x in dirty if x.strip()]}


def _machine() -> dict:
    import torch

    import himem

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                check=False).stdout.strip()
    except OSError:
        commit = ""
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "load_avg_start": list(os.getloadavg()), "torch": torch.__version__, "himem": himem.__version__,
            "git_commit": commit}


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _table(rows: list[dict]) -> str:
    lines = ["| run | stage killed | at s (of ref s) | resumed ok | equal to reference | lost | notes |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        k = r.get("kill") or {}
        at = f"{k['at_s']:.2f} ({r['ref_seconds']:.2f})" if k else "-"
        notes = []
        if k:
            if k.get("ended_first"):
                notes.append(f"ended before the kill {len(k['ended_first'])}x, started again")
            notes.append(("killed; " if k["killed"] else "ENDED BEFORE THE KILL; ") + k.get("on_disk", ""))
            if k.get("killed") and not k.get("group_gone", True):
                notes.append("PROCESS GROUP SURVIVED")
        if r.get("failed"):
            notes.append(r["failed"])
        for stg, items in r["differs"].items():
            notes.append(f"{stg} differs: {', '.join(items[:3])}{' ...' if len(items) > 3 else ''} ({len(items)} items)")
        notes += r["lost"]
        if r["leftovers"]:
            notes.append(f"leftovers: {', '.join(r['leftovers'][:3])}{' ...' if len(r['leftovers']) > 3 else ''}")
        lines.append(f"| {r['run']} | {r['stage'] or 'none (control)'} | {at} | {'yes' if r['ok'] else '**no**'} | "
                     f"{'yes' if r['equal'] else '**no**'} | {'**yes**' if r['lost'] else 'no'} | {'; '.join(notes)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=10, help="killed runs")
    ap.add_argument("--seed", type=int, default=0, help="seeds the stage and delay picks")
    ap.add_argument("--stages", default=",".join(STAGES), help="comma list of stages a run may kill")
    ap.add_argument("--last-stage", default=None, choices=STAGES,
                    help="end the chain here (default: eval; the test stops after the last stage of --stages)")
    ap.add_argument("--window", default="0.2,0.95", help="the kill delay: uniform in these fractions of the command's "
                    "reference wall time")
    ap.add_argument("--no-control", action="store_true", help="skip the second uninterrupted chain (run 0)")
    ap.add_argument("--task", default="pick_place")
    ap.add_argument("--episodes", type=int, default=4, help="collected episodes")
    ap.add_argument("--image-size", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2, help="collect and eval worker processes")
    ap.add_argument("--steps", type=int, default=60, help="trainN.steps of every stage")
    ap.add_argument("--save-every", type=int, default=4, help="trainN.save_every of every stage")
    ap.add_argument("--skill-steps", type=int, default=12, help="skills.steps (Stage II discovery)")
    ap.add_argument("--eval-episodes", type=int, default=3)
    ap.add_argument("--tmp", default=None, help="parent of the work directory (default: the system temp dir)")
    ap.add_argument("--no-snapshot", action="store_true", help="run the working tree's src/himem as it is (default: a copy "
                    "taken at the start, so edits made meanwhile do not mix code versions)")
    ap.add_argument("--keep", action="store_true", help="keep every run's directory and logs")
    ap.add_argument("--out", default=str(ROOT / "results" / "kill_resume.json"), help="results JSON ('' = none)")
    a = ap.parse_args(argv)
    stages = [s for s in a.stages.split(",") if s]
    unknown = [s for s in stages if s not in STAGES]
    if unknown or not stages:
        ap.error(f"--stages: unknown {unknown}; choose from {', '.join(STAGES)}")
    last = a.last_stage or (STAGES[max(STAGES.index(s) for s in stages)] if a.stages != ",".join(STAGES) else "eval")
    if STAGES.index(last) < max(STAGES.index(s) for s in stages):
        ap.error(f"--last-stage {last} comes before a stage of --stages")
    lo, hi = (float(x) for x in a.window.split(","))
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t_start = time.perf_counter()
    cmds = commands(a)
    base = Path(tempfile.mkdtemp(prefix="himem-kill-resume-", dir=a.tmp))
    work, logs = base / "work", base / "logs"
    logs.mkdir()
    source = snapshot_source(base) if not a.no_snapshot else {"snapshot": False}
    machine = {**_machine(), "source": source}
    rows: list[dict] = []
    try:
        print(f"reference chain in {work} (up to {last}) ...", flush=True)
        ref_rec = chain(a, cmds, work, logs / "reference.log", last)
        if not ref_rec["ok"]:
            print((logs / "reference.log").read_text()[-4000:])
            raise SystemExit(f"the reference chain failed: {ref_rec['failed']} (log: {logs / 'reference.log'})")
        ref = artifacts(work, last)
        ref_lost, ref_junk = lost(a, work, last)
        if ref_lost:
            raise SystemExit(f"the reference chain already lost something: {ref_lost}")
        ref_seconds = ref_rec["seconds"]
        print("reference seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in ref_seconds.items()), flush=True)
        if a.keep:
            shutil.copytree(work, base / "reference")
        rng = random.Random(a.seed)
        plan = [(None, 0.0)] if not a.no_control else []
        for stage in pick_stages(rng, stages, a.runs):
            plan.append((stage, round(ref_seconds[stage] * rng.uniform(lo, hi), 3)))
        for n, (stage, delay) in enumerate(plan, start=0 if not a.no_control else 1):
            t0 = time.perf_counter()
            rec = chain(a, cmds, work, logs / f"run{n:02d}.log", last, kill=(stage, delay, rng, (lo, hi)) if stage else None)
            row = {"run": n, "stage": stage, "delay_s": delay, "ref_seconds": ref_seconds.get(stage, 0.0) if stage else 0.0,
                   **rec}
            if rec["ok"]:
                row["differs"] = differences(ref, artifacts(work, last))
                row["lost"], row["leftovers"] = lost(a, work, last)
            else:
                row["differs"], row["lost"], row["leftovers"] = {"(chain failed)": ["not compared"]}, ["not checked"], []
                row["log_tail"] = (logs / f"run{n:02d}.log").read_text()[-3000:]
            row["equal"] = rec["ok"] and not row["differs"]
            row["wall_s"] = round(time.perf_counter() - t0, 1)
            rows.append(row)
            k = rec.get("kill") or {}
            print(f"run {n}: kill {stage or '-'} at {k.get('at_s', 0):.2f} s ({'killed' if k.get('killed') else 'no kill'}"
                  f"; {k.get('on_disk', '')}) -> ok {rec['ok']}, equal {row['equal']}, lost {bool(row['lost'])}"
                  f"{', differs: ' + json.dumps(row['differs']) if row['differs'] else ''} [{row['wall_s']} s]", flush=True)
            if a.keep:
                shutil.copytree(work, base / f"run{n:02d}")
    finally:
        if not a.keep:
            shutil.rmtree(base, ignore_errors=True)
        else:
            print(f"kept {base}")
    killed_rows = [r for r in rows if r["stage"]]
    n_eq = sum(r["equal"] for r in killed_rows)
    n_lost = sum(bool(r["lost"]) for r in killed_rows)
    n_killed = sum(bool((r.get("kill") or {}).get("killed")) for r in killed_rows)
    control = [r for r in rows if not r["stage"]]
    print()
    print(_table(rows))
    summary = (f"{len(killed_rows)} runs, {n_eq} equal to the uninterrupted run, {n_lost} lost anything "
               f"({n_killed} killed before their command ended, {len(killed_rows) - n_killed} ended first every time; control run "
               f"{'equal' if control and control[0]['equal'] else 'NOT equal' if control else 'skipped'})")
    print("\n" + summary)
    wall = round(time.perf_counter() - t_start, 1)
    print(f"wall time {wall} s")
    if a.out:
        res = {"summary": summary, "runs": len(killed_rows), "equal": n_eq, "lost_anything": n_lost, "killed_before_the_end": n_killed,
               "control_equal": control[0]["equal"] if control else None, "wall_seconds": wall,
               "reference_seconds": ref_seconds, "reference_leftovers": ref_junk,
               "config": {**{k: v for k, v in vars(a).items() if k not in ("out", "tmp", "keep")}, "last_stage": last,
                          "commands": {s: " ".join(["himem", *c[3:]]) for s, c in cmds.items()},
                          "resume_flags": RESUME_FLAGS},
               "machine": {**machine, "load_avg_end": list(os.getloadavg())}, "rows": rows}
        _atomic_write(Path(a.out), json.dumps(res, indent=2) + "\n")
        print(f"wrote {a.out}")
    ok = all(r["ok"] and r["equal"] and not r["lost"] for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
