"""LIBERO's evaluation over many workers (``--workers N``: spawned processes; ``--ray ADDRESS``: Ray actors): how units
are handed out, what a failing worker says, the argument checks (here, without LIBERO or ray), and (in the LIBERO
venv, `make test-libero`) the same episodes from 1 worker, 2 processes and a two-worker local Ray cluster, a resumed
run that adds only the missing episodes, and a killed one that loses only those in flight."""

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from himem.envclients import libero as L
from himem.envclients import pool as P

ROOT = Path(__file__).resolve().parents[2]
ENV_PY = ROOT / ".venv-libero" / "bin" / "python"
KEYS = ("suite", "task", "episode", "init_state", "seed", "success", "steps", "max_steps")

TOY = '''
import os, time

class Toy:
    """A worker without a simulator: a unit is (name, value); "die" exits the process, "raise" raises."""

    def __init__(self, fail_start=False):
        if fail_start:
            raise ConnectionRefusedError("[Errno 111] Connect call failed ('127.0.0.1', 1)")

    def run(self, unit):
        name, value = unit
        if name == "die":
            time.sleep(0.2)
            os._exit(3)
        if name == "raise":
            raise ValueError(f"bad unit {value}\\nsecond line")
        return value * 10, os.getpid()

    def close(self):
        pass
'''


# ---- without LIBERO -------------------------------------------------------------------------------------------------------
def test_the_picker_keeps_each_worker_on_one_task_and_shares_the_task_with_the_most_left():
    p = P.Picker({0: ["a0", "a1", "a2"], 1: ["b0", "b1", "b2", "b3", "b4"], 2: ["c0"]})
    seq = [(w, p.next(w)) for w in (0, 1)]
    assert seq == [(0, (0, "a0")), (1, (1, "b0"))]  # each worker starts on a task nobody has started
    assert [p.next(0)[1] for _ in range(2)] == ["a1", "a2"]  # then stays on its own
    assert p.next(0) == (2, "c0")  # its task done: the first task nobody has started
    assert p.next(0) == (1, "b1")  # none left: the task with the most units left, shared
    assert p.next(1) == (1, "b2") and p.next(0) == (1, "b3") and p.next(1) == (1, "b4")
    assert p.next(0) is None and p.next(1) is None and p.empty()
    one = P.Picker({3: [0, 1], 5: [2]})  # one worker: the tasks in order, each once, as the serial loop ran them
    assert [one.next(0) for _ in range(4)] == [(3, 0), (3, 1), (5, 2), None]


def test_a_held_back_task_gets_no_unit_until_one_in_flight_is_done():
    have = {0: 0}
    p = P.Picker({0: [0, 1, 2, 3]}, can_take=lambda k: have[k] + p.in_flight[k] < 2)  # collect: 2 demonstrations wanted
    assert p.next(0) == (0, 0) and p.next(1) == (0, 1) and p.next(2) is None  # two in flight: enough if both succeed
    p.done(0)  # attempt 0 failed
    assert p.next(2) == (0, 2)
    have[0] += 1
    p.done(0)  # attempt 1 succeeded: 1 + 1 in flight
    assert p.next(1) is None


def test_drive_hands_every_unit_out_once_and_passes_each_result_on(tmp_path):
    class Double:
        def run(self, unit):
            return 2 * unit[1]

        def close(self):
            pass

    got = {}
    with P.InlinePool(Double, {}) as pool:
        P.drive(pool, P.Picker({0: [(0, 1), (0, 2)], 1: [(1, 3)]}), lambda u, r: got.setdefault(u, r))
    assert got == {(0, 1): 2, (0, 2): 4, (1, 3): 6}


@pytest.fixture
def toy(tmp_path, monkeypatch):
    (tmp_path / "himem_toy_worker.py").write_text(TOY)
    monkeypatch.syspath_prepend(str(tmp_path))  # a spawned child gets this sys.path, so it imports the module too
    import himem_toy_worker

    yield himem_toy_worker.Toy
    sys.modules.pop("himem_toy_worker", None)


def _desc(u):
    return f"libero_object task 0 episode {u[1]}"


def test_local_workers_run_in_their_own_processes_and_a_dying_or_raising_one_ends_the_run_in_one_line(tmp_path, toy):
    got = {}
    with P.LocalPool(2, toy, {}, tmp_path / "logs", _desc) as pool:
        P.drive(pool, P.Picker({0: [("ok", i) for i in range(4)]}), lambda u, r: got.setdefault(u[1], r))
    assert {k: v[0] for k, v in got.items()} == {0: 0, 1: 10, 2: 20, 3: 30}
    assert len({v[1] for v in got.values()}) == 2 and os.getpid() not in {v[1] for v in got.values()}
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == ["worker-0.log", "worker-1.log"]

    died = r"worker \d exited with code 3 on libero_object task 0 episode 7; its log: .*worker-\d\.log$"
    raised = r"worker \d failed on libero_object task 0 episode 5: ValueError: bad unit 5; its log: .*worker-\d\.log$"
    for unit, msg in ((("die", 7), died), (("raise", 5), raised)):
        t0 = time.time()
        with pytest.raises(P.PoolError) as e, P.LocalPool(2, toy, {}, tmp_path / "logs", _desc) as pool:
            P.drive(pool, P.Picker({0: [("ok", 0), unit, ("ok", 2), ("ok", 3)]}), lambda u, r: None)
        assert re.fullmatch(msg, str(e.value)) and "\n" not in str(e.value)
        assert time.time() - t0 < 60  # no hang
        assert all(not p.is_alive() for p in pool.procs)  # the other worker is ended too
    log = (tmp_path / "logs" / str(e.value).rsplit("/", 1)[1]).read_text()
    assert "Traceback" in log and "ValueError: bad unit 5" in log  # the traceback is in the worker's log

    with pytest.raises(P.PoolError, match=r"^worker \d failed while starting: ConnectionRefusedError: \[Errno 111\].*; its log: "):
        P.LocalPool(2, toy, {"fail_start": True}, tmp_path / "logs", _desc)


def test_workers_and_ray_addresses_are_checked_and_ray_is_imported_only_when_asked_for(tmp_path, monkeypatch):
    with pytest.raises(L.ArgumentError, match=r"^--workers: 0; give 1 or more"):
        L.evaluate("noop", "libero_object", None, 1, tmp_path, workers=0)
    with pytest.raises(L.ArgumentError, match=r"^--workers: -1; give 1 or more"):
        L.collect("libero_object", None, 1, tmp_path, workers=-1)
    with pytest.raises(SystemExit, match=r"^--ray: 'localhost' is not a Ray address; give local .*, auto .*ray://HOST:10001"):
        L.main(["eval", "--policy", "noop", "--suite", "libero_object", "--out", str(tmp_path), "--ray", "localhost"])
    for ok in ("local", "auto", "ray://10.0.0.1:10001", "10.0.0.1:6379"):
        assert P.parse_ray(ok) == ok
    assert L.parse_workers(None, None) == 1 and L.parse_workers(None, "local") is None  # Ray: one per CPU
    assert "libero.libero" not in sys.modules and "ray" not in sys.modules
    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    with pytest.raises(P.PoolError, match=r"^--ray: ray is not installed in this environment \(.*\); install it with "
                                          r"make env-libero-ray \(pip install -r envs/libero/requirements-ray.txt\)$"):
        P.RayPool("local", 2, dict, {}, str)


# ---- in the LIBERO venv -----------------------------------------------------------------------------------------------------
def _env():
    return dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore",
                PYTHONPATH=str(ROOT / "src"))


def _cmd(out: Path, *more: str, policy: str = "expert", episodes: int = 4) -> list[str]:
    if not ENV_PY.exists():
        pytest.fail(f"no LIBERO venv at {ENV_PY}: run `make env-libero env-libero-ray` first (or `make test-libero`, "
                    "which builds it and runs these tests)")
    return [str(ENV_PY), "-m", "himem.envclients.libero", "eval", "--policy", policy, "--suite", "libero_object",
            "--tasks", "0", "--episodes", str(episodes), "--videos", "0", "--out", str(out), "--no-progress", *more]


def _run(cmd: list[str], timeout: float = 900) -> float:  # a guard against a hang: a Ray cluster's start on 2 loaded cores took > 300 s
    t0 = time.time()
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, check=False, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return time.time() - t0


def _rows(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]


def _results(out: Path) -> dict[int, tuple]:
    rows = _rows(out)
    by_ep = {r["episode"]: tuple(r[k] for k in KEYS) for r in rows}
    assert len(by_ep) == len(rows), f"an episode written twice: {[r['episode'] for r in rows]}"
    return by_ep


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The scripted expert on LIBERO-Object task 0, episodes 0-3, in one process (the reference)."""
    out = tmp_path_factory.mktemp("serial")
    _run(_cmd(out))
    res = _results(out)
    assert sorted(res) == [0, 1, 2, 3] and all(r[KEYS.index("success")] for r in res.values())
    return out, res


@pytest.mark.slow
@pytest.mark.libero
def test_two_worker_processes_give_the_episodes_one_process_gives(serial, tmp_path):
    _run(_cmd(tmp_path, "--workers", "2"))
    assert _results(tmp_path) == serial[1]
    logs = sorted((tmp_path / "logs").glob("worker-*.log"))
    assert len(logs) == 2
    pids = {int(re.search(r"worker pid (\d+)", p.read_text())[1]) for p in logs}
    assert len(pids) == 2  # two processes; each built the task's env once and ran its episodes there
    assert all(p.read_text().count("pid") == 1 for p in logs)


@pytest.mark.slow
@pytest.mark.libero
def test_a_resumed_run_with_workers_adds_only_the_missing_episodes(serial, tmp_path):
    pre = [r for r in _rows(serial[0]) if r["episode"] in (1, 3)]
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in pre))  # a run killed after 2 of 4
    _run(_cmd(tmp_path, "--workers", "2"))
    rows = _rows(tmp_path)
    assert len(rows) == 4 and rows[:2] == pre  # the finished episodes are kept as they were, not run again
    assert _results(tmp_path) == serial[1]
    _run(_cmd(tmp_path, "--workers", "2"))  # nothing left: nothing written
    assert len(_rows(tmp_path)) == 4


@pytest.mark.slow
@pytest.mark.libero
def test_a_killed_run_loses_only_the_episodes_in_flight_and_its_workers_end_with_it(serial, tmp_path):
    proc = subprocess.Popen(_cmd(tmp_path, "--workers", "2", policy="expert", episodes=4), env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = tmp_path / "episodes.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and not (log.exists() and log.read_text().count("\n") >= 1):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)  # no cleanup in the driver
    proc.wait()
    n = log.read_text().count("\n")
    assert 1 <= n < 4, f"{n} episodes finished before the kill; the test needs 1 to 3"
    pids = [int(re.search(r"worker pid (\d+)", p.read_text())[1]) for p in sorted((tmp_path / "logs").glob("worker-*.log"))]
    deadline = time.time() + 15
    while time.time() < deadline and any(Path(f"/proc/{p}").exists() for p in pids):
        time.sleep(0.2)
    assert not any(Path(f"/proc/{p}").exists() for p in pids), "a worker outlived its killed driver"
    _run(_cmd(tmp_path, "--workers", "2"))
    assert _results(tmp_path) == serial[1]  # every episode once


@pytest.mark.slow
@pytest.mark.libero
def test_a_local_two_worker_ray_cluster_gives_the_same_episodes_and_ships_the_videos_back(serial, tmp_path):
    code = "import ray, sys; sys.exit(0 if ray.__version__ == '2.61.0' else 1)"
    r = subprocess.run([str(ENV_PY), "-c", code], capture_output=True, text=True, check=False)
    if r.returncode:
        pytest.fail(f"no ray 2.61.0 in {ENV_PY}: run `make env-libero-ray` (`make test-libero` does) ({r.stderr[-300:]})")
    cmd = _cmd(tmp_path, "--ray", "local", "--workers", "2")
    cmd[cmd.index("--videos") + 1] = "1"
    _run(cmd + ["--size", "32"])
    assert _results(tmp_path) == serial[1]
    videos = {r["episode"]: r["video"] for r in _rows(tmp_path)}
    assert videos[1] is None and videos[2] is None and videos[3] is None
    assert Path(videos[0]) == tmp_path / "videos" / "libero_object__00__00.mp4" and Path(videos[0]).stat().st_size > 0
    assert not (tmp_path / "logs").exists()  # Ray keeps its workers' logs itself


@pytest.mark.slow
@pytest.mark.libero
def test_each_worker_is_its_own_session_on_the_served_policy(tmp_path):
    from himem.policies.himem_policy import HiMemPolicy
    from himem.serve.server import PolicyServer
    from himem.testing.standins import make_model, tiny_cfg

    cfg = tiny_cfg()
    cfg.data = dataclasses.replace(cfg.data, cameras=["agentview", "wrist"], image_size=32)
    pol = HiMemPolicy(make_model(cfg, proprio_dim=8, action_dim=7), cfg, None)
    with PolicyServer(pol.new_session, metadata=pol.metadata(), port=0) as srv:
        _run(_cmd(tmp_path, "--workers", "2", "--max-steps", "3", policy=f"ws://127.0.0.1:{srv.port}", episodes=2))
        assert srv.sessions == 2
    rows = _rows(tmp_path)
    assert sorted(r["episode"] for r in rows) == [0, 1] and all(r["steps"] == 3 and r["size"] == 32 for r in rows)
