"""Where the quickstart's time goes: each phase's wall time, and what every process spends its CPU on.

    python benchmarks/bench_quickstart_profile.py --out runs/profile [--rate 50] [--json FILE] [-- QUICKSTART ARGS]
    python benchmarks/bench_quickstart_profile.py --out runs/profile --analyze   # re-read a finished profile

It runs ``himem quickstart --out OUT/quickstart QUICKSTART ARGS`` under py-spy (``py-spy record --subprocesses``, the
``profile`` extra), which samples the Python stacks of the quickstart and of every worker it spawns (collection,
flow, the Stage III variants, evaluation) from outside, ``--rate`` times a second per thread, without touching the
code it samples. Then:

- **phases** (wall clock): from the quickstart's own log (``OUT/quickstart.log``, every step's start and finish):
  collection, flow, Stage I, latents, Stage II, Stage III (from its start to the last variant's end, evaluation
  units on a freed worker included), the evaluation after it, the report; and the time before the first step
  (imports, option checks).
- **work** (CPU seconds, samples / rate): every sample is assigned to the job whose entry function is the outermost
  on its stack (``STAGE_RULES``: collection, flow, Stage I, latents, Stage II, Stage III, evaluation, cue swap,
  report, or start-up), and to an **activity** by its innermost frame that a rule in ``ACTIVITY_RULES`` knows
  (rendering, physics, the expert, store reads and writes, optical flow, the data pipeline, forward, backward, the
  optimizer, checkpoints, imports, progress bars). Time in C is charged to the Python frame that called it, so
  ``mj_step`` is physics and a conv is forward. Threads blocked in a wait (a lock, a queue, a selector) are not
  CPU and are left out.

A profile is taken on a machine with nothing else running (``loadavg_at_start`` in the JSON says how idle it was):
on a shared machine the walls grow, while the work shares stay about the same. A killed run resumes (the quickstart
skips its finished steps) and appends a new segment ``OUT/pyspy/segment-K.txt``; ``--analyze`` merges the segments.
The samples of a segment that was killed before py-spy wrote them are lost, and the JSON counts the segments.

Prints both tables and writes JSON (default benchmarks/results/quickstart_profile.json) with the quickstart's
config, the machine (CPU model, cores) and the sampling rate.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# ---- stacks -------------------------------------------------------------------------------------------------------
Frame = tuple[str, str]  # (function, file relative to its site-packages / stdlib root, as py-spy prints it)


@dataclass
class Sample:
    pid: int
    frames: list[Frame]  # outermost first
    count: int


_FRAME = re.compile(r"^(?P<func>.*) \((?P<file>[^()]*?)(?::\d+)?\)$")
_PROCESS = re.compile(r'^process (?P<pid>\d+):"(?P<cmd>.*?)"$')


def parse_frame(s: str) -> Frame:
    m = _FRAME.match(s.strip())
    return (m["func"], m["file"]) if m else (s.strip(), "")


def parse_raw(text: str) -> list[Sample]:
    """py-spy's raw (collapsed) format: one stack per line, ``process PID:"CMD";frame;...;frame COUNT``, frames as
    ``func (file:line)``, outermost first. The command line may itself hold ``;`` (``python -c "a; b"``), so the
    process token ends at its closing quote."""
    out = []
    for line in text.splitlines():
        line = line.rstrip()
        if not line:
            continue
        stack, _, n = line.rpartition(" ")
        if not n.isdigit():
            raise ValueError(f"py-spy raw line without a sample count: {line[:120]!r}")
        pid = -1
        if stack.startswith("process "):
            end = stack.find('";')
            head, stack = (stack, "") if end < 0 else (stack[: end + 1], stack[end + 2 :])
            m = _PROCESS.match(head)
            pid = int(m["pid"]) if m else -1
        frames = [parse_frame(f) for f in stack.split(";") if f] if stack else []
        out.append(Sample(pid, frames, int(n)))
    return out


# ---- what a sample is doing ----------------------------------------------------------------------------------------
def _in(file: str, *prefixes: str) -> bool:
    return file.startswith(prefixes)


# (job, rule): the outermost frame a rule matches names the job
STAGE_RULES: list[tuple[str, callable]] = [
    ("report", lambda f, p: _in(p, "himem/quickstart/report.py") or f == "_memory_timelines"),
    ("collection", lambda f, p: _in(p, "himem/envs/record.py") or f == "Pipeline.collect"),
    ("flow", lambda f, p: _in(p, "himem/flow/") or f == "Pipeline.flow"),
    ("stage I", lambda f, p: p == "himem/stages/stage1.py" and f == "train"),
    ("latents", lambda f, p: p == "himem/stages/stage1.py" and f == "extract_latents"),
    ("stage II", lambda f, p: p == "himem/stages/stage2.py" and f == "train"),
    ("stage III", lambda f, p: (p == "himem/stages/stage3.py" and f == "train") or f == "_train_variant_job"),
    ("cue swap", lambda f, p: p == "himem/eval/cue_swap.py" and f == "cue_swap"),
    ("evaluation", lambda f, p: _in(p, "himem/eval/")),
]
JOBS = [j for j, _ in STAGE_RULES] + ["start-up / other"]

_WAITS = {"wait", "select", "poll", "acquire", "get", "_recv_bytes", "_recv", "recv_bytes", "recv", "sleep", "join"}
_STDLIB_WAIT_FILES = ("threading.py", "selectors.py", "queue.py", "multiprocessing/", "concurrent/futures/",
                      "asyncio/", "subprocess.py", "socket.py")


def is_wait(frames: list[Frame]) -> bool:
    """A thread blocked in the standard library (a lock, a queue, a selector, a pool's idle worker): no CPU."""
    if not frames:
        return True
    func, file = frames[-1]
    name = func.rsplit(".", 1)[-1]
    return bool(_in(file, *_STDLIB_WAIT_FILES) and (name in _WAITS or name == "_worker" or name.startswith("_wait")))


# (activity, rule): the innermost frame a rule matches names the activity
ACTIVITY_RULES: list[tuple[str, callable]] = [
    ("backward", lambda f, p: _in(p, "torch/autograd/") or (p == "torch/_tensor.py" and f.endswith("backward"))),
    ("optimizer", lambda f, p: _in(p, "torch/optim/", "torch/nn/utils/clip_grad")),
    ("checkpoints", lambda f, p: _in(p, "himem/train/checkpoint.py", "safetensors/")),
    ("store i/o", lambda f, p: _in(p, "zarr/", "numcodecs/", "himem/data/store.py", "blosc")),
    ("video", lambda f, p: _in(p, "imageio", "av/", "himem/eval/video")),
    ("render", lambda f, p: _in(p, "mujoco/rendering/", "mujoco/renderer", "mujoco/gl_context", "mujoco/egl", "OpenGL/")
     or (_in(p, "himem/envs/") and "render" in f.lower())),
    ("expert", lambda f, p: _in(p, "himem/envs/experts.py")),
    ("physics", lambda f, p: _in(p, "himem/envs/", "mujoco/", "gymnasium/")),
    ("optical flow", lambda f, p: _in(p, "himem/flow/", "cv2/")),
    ("data pipeline", lambda f, p: _in(p, "himem/data/", "himem/artifacts/", "torch/utils/data/", "numpy/")),
    ("forward", lambda f, p: _in(p, "himem/models/", "himem/policies/", "torch/")),
    ("progress", lambda f, p: _in(p, "tqdm/")),
    ("training loop", lambda f, p: _in(p, "himem/train/", "himem/stages/")),
]
ACTIVITIES = ["imports"] + [a for a, _ in ACTIVITY_RULES] + ["other"]


def job_of(frames: list[Frame]) -> str:
    for func, file in frames:  # outermost first
        for job, rule in STAGE_RULES:
            if rule(func, file):
                return job
    return "start-up / other"


def activity_of(frames: list[Frame]) -> str:
    if any(file.startswith("<frozen importlib") for _, file in frames):  # module-level code runs at import time
        return "imports"
    for func, file in reversed(frames):  # innermost first
        for act, rule in ACTIVITY_RULES:
            if rule(func, file):
                return act
    return "other"


def work_table(samples: list[Sample], rate: float) -> dict:
    """{job: {"cpu_s", "activities": {activity: cpu_s}}}, and the waits left out, in seconds."""
    cpu: dict[str, Counter] = defaultdict(Counter)
    waited = 0
    for s in samples:
        if is_wait(s.frames):
            waited += s.count
            continue
        cpu[job_of(s.frames)][activity_of(s.frames)] += s.count
    jobs = {j: {"cpu_s": round(sum(c.values()) / rate, 2),
                "activities": {a: round(n / rate, 2) for a, n in sorted(c.items(), key=lambda kv: -kv[1])}}
            for j, c in sorted(cpu.items(), key=lambda kv: JOBS.index(kv[0]))}
    return {"jobs": jobs, "cpu_s": round(sum(sum(c.values()) for c in cpu.values()) / rate, 2),
            "waiting_s": round(waited / rate, 2)}


# ---- phases from the quickstart's log -------------------------------------------------------------------------------
_LOG = re.compile(r"^\[quickstart (\d\d:\d\d:\d\d)\] (.*)$")
PHASES = ["collection", "flow", "stage I", "latents", "stage II", "stage III", "evaluation", "report"]


def _phase_of_step(step: str) -> str | None:
    if step.startswith("collect_"):
        return "collection"
    return {"flow": "flow", "stage1": "stage I", "extract_latents": "latents", "stage2": "stage II"}.get(step)


def phases_from_log(text: str) -> dict:
    """Wall seconds per phase from the ``[quickstart HH:MM:SS] ...`` lines of one or more segments' logs: a step's
    phase runs from its ``STEP ...`` line to its ``STEP: finished`` line; Stage III from its start to the last
    variant's end; the evaluation from ``evaluate:`` to ``report:``. A day rollover is followed; a resumed
    segment's skipped steps take no time, and a phase cut by a kill ends at its segment's last line."""
    walls: dict[str, float] = Counter()
    day, last = datetime(2000, 1, 1), None
    phase, since = None, None
    stage3_open: set[str] = set()

    def close(t: datetime | None) -> None:
        nonlocal phase, since
        if phase is not None and since is not None and t is not None:
            walls[phase] += (t - since).total_seconds()
        phase, since = None, None

    for line in text.splitlines():
        if line.startswith("# segment"):  # a new invocation: whatever was open ended with the last one's last line
            close(last)
            stage3_open.clear()
            continue
        m = _LOG.match(line.strip())
        if not m:
            continue
        t = datetime.combine(day.date(), datetime.strptime(m[1], "%H:%M:%S").time())
        if last is not None and t < last - timedelta(hours=1):  # past midnight
            day += timedelta(days=1)
            t += timedelta(days=1)
        last, msg = t, m[2]
        step = msg.split(" ", 1)[0].rstrip(":")
        if msg.endswith(" ...") and _phase_of_step(step):
            close(t)
            phase, since = _phase_of_step(step), t
        elif msg.endswith(": finished in " + msg.rsplit(" ", 2)[-2] + " s") and _phase_of_step(step) == phase:
            close(t)
        elif (mm := re.match(r"stage3: (.*), \d+ at a time .*\.\.\.$", msg)) or re.match(r"stage3_\w+ \.\.\.$", msg):
            if phase != "stage III":
                close(t)
                phase, since = "stage III", t
            stage3_open |= set(mm[1].split(", ")) if mm else {step[len("stage3_"):]}
        elif re.match(r"stage3_\w+: finished", msg):
            stage3_open.discard(step[len("stage3_"):])
            if not stage3_open and phase == "stage III":
                close(t)
        elif msg.startswith("evaluate:") and phase != "evaluation":
            close(t)
            phase, since = "evaluation", t
        elif msg.startswith("report:"):
            close(t)
    close(last)
    return {p: round(walls[p], 1) for p in PHASES if p in walls}


# ---- the run ----------------------------------------------------------------------------------------------------------
def py_spy() -> str:
    exe = shutil.which("py-spy", path=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    if exe is None:
        raise SystemExit("bench_quickstart_profile: py-spy is not installed; install the profile extra "
                         "(pip install -e '.[profile]', or make install-test), then re-run")
    return exe


def machine() -> dict:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu": model or platform.processor(), "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "loadavg_at_start": load}


def run_profiled(out: Path, rate: int, qs_args: list[str]) -> dict:
    """One segment: the quickstart under py-spy; its log appended to OUT/quickstart.log. Returns the segment's facts."""
    seg_dir = out / "pyspy"
    seg_dir.mkdir(parents=True, exist_ok=True)
    k = len(list(seg_dir.glob("segment-*.txt")))
    seg = seg_dir / f"segment-{k}.txt"
    cmd = [py_spy(), "record", "--subprocesses", "--rate", str(rate), "--format", "raw", "--output", str(seg), "--",
           sys.executable, "-m", "himem.cli.main", "quickstart", "--out", str(out / "quickstart"), *qs_args]
    facts = {"segment": seg.name, "rate": rate, "command": cmd[cmd.index("--") + 1 :], "machine": machine(),
             "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    t0 = time.time()
    with open(out / "quickstart.log", "a") as log:
        log.write(f"# segment {k} started {facts['started']}\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
        for line in proc.stdout:
            sys.stdout.write(line)
            log.write(line)
            log.flush()
        rc = proc.wait()
    facts["seconds"] = round(time.time() - t0, 1)
    facts["rc"] = rc
    segs = json.loads((out / "segments.json").read_text()) if (out / "segments.json").exists() else []
    tmp = out / "segments.json.tmp"
    tmp.write_text(json.dumps([*segs, facts], indent=2))
    tmp.replace(out / "segments.json")
    if rc != 0:
        raise SystemExit(f"bench_quickstart_profile: the quickstart exited with {rc} (log: {out / 'quickstart.log'}); "
                         "re-run the same command to resume it")
    return facts


def analyze(out: Path, rate: int) -> dict:
    segs = sorted((out / "pyspy").glob("segment-*.txt"))
    if not segs:
        raise SystemExit(f"bench_quickstart_profile: no py-spy segments under {out / 'pyspy'}; run without --analyze first")
    samples = [s for p in segs for s in parse_raw(p.read_text())]
    facts = json.loads((out / "segments.json").read_text()) if (out / "segments.json").exists() else []
    rates = {f.get("rate", rate) for f in facts}
    log = (out / "quickstart.log").read_text() if (out / "quickstart.log").exists() else ""
    phases = phases_from_log(log)
    results = out / "quickstart" / "results.json"
    res = json.loads(results.read_text()) if results.exists() else {}
    seg_seconds = sum(f.get("seconds", 0.0) for f in facts)
    phases["before the first step / after the last"] = round(max(0.0, seg_seconds - sum(phases.values())), 1) if facts else None
    return {
        "phases_wall_s": phases,
        "pipeline_wall_s": res.get("wall_seconds"),
        "command_wall_s": round(seg_seconds, 1) if facts else None,
        "work": work_table(samples, rate),
        "rate_hz": rate if len(rates) <= 1 else sorted(rates),
        "segments": [{k: f.get(k) for k in ("segment", "started", "seconds", "rc")} for f in facts] or [p.name for p in segs],
        "machine": facts[0]["machine"] if facts else machine(),
        "quickstart_command": facts[0]["command"] if facts else None,
        "step_seconds": res.get("step_seconds"),
        "config": res.get("config"),
        "tasks": {t: {"episodes": v.get("episodes"), "success": v.get("success")} for t, v in res.get("tasks", {}).items()},
    }


def print_tables(r: dict) -> None:
    ph = r["phases_wall_s"]
    total = sum(v for v in ph.values() if v)
    print(f"\nphases (wall clock; {r['machine']['cores']} cores, {r['machine']['cpu']})")
    print("| phase | wall s | share |\n|---|---:|---:|")
    for p, v in ph.items():
        if v is not None:
            print(f"| {p} | {v:.0f} | {100 * v / max(total, 1e-9):.0f}% |")
    print(f"| total | {total:.0f} | |")
    w = r["work"]
    acts = [a for a in ACTIVITIES if any(a in j["activities"] for j in w["jobs"].values())]
    print(f"\nwork (CPU seconds from py-spy samples at {r['rate_hz']} Hz; {w['waiting_s']:.0f} s of blocked threads left out)")
    print("| job | CPU s | " + " | ".join(acts) + " |")
    print("|---|---:|" + "---:|" * len(acts))
    for job, j in w["jobs"].items():
        cells = [f"{100 * j['activities'].get(a, 0) / max(j['cpu_s'], 1e-9):.0f}%" if j["activities"].get(a) else ""
                 for a in acts]
        print(f"| {job} | {j['cpu_s']:.0f} | " + " | ".join(cells) + " |")
    print(f"| all | {w['cpu_s']:.0f} | " + " | ".join(
        f"{100 * sum(j['activities'].get(a, 0) for j in w['jobs'].values()) / max(w['cpu_s'], 1e-9):.0f}%" for a in acts) + " |")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    qs_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="profile directory (re-run to resume a killed profile)")
    ap.add_argument("--rate", type=int, default=50, help="py-spy samples per second per thread")
    ap.add_argument("--analyze", action="store_true", help="only read the segments already under --out")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "quickstart_profile.json")
    args = ap.parse_args(argv)
    if args.rate <= 0:
        ap.error(f"--rate must be a positive number of samples per second, got {args.rate}")
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.analyze:
        if (args.out / "quickstart" / "results.json").exists():
            print(f"{args.out / 'quickstart'} has finished already; analysing it (--analyze)")
        else:
            run_profiled(args.out, args.rate, qs_args)
    r = analyze(args.out, args.rate)
    print_tables(r)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.json.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(r, indent=2, default=str))
    tmp.replace(args.json)
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
