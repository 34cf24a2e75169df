"""Pool workers end when their parent is killed (himem.workers.watch_parent)."""

import os
import signal
import subprocess
import sys
import time

import pytest

SCRIPT = '''
import multiprocessing as mp, sys, time
from himem.workers import watch_parent

def sleeper(_):
    time.sleep(120)

if __name__ == "__main__":
    pool = mp.get_context("spawn").Pool(1, initializer=watch_parent if sys.argv[1] == "watch" else None)
    pool.apply_async(sleeper, (0,))
    time.sleep(1.0)
    print(pool._pool[0].pid, flush=True)
    time.sleep(120)
'''


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return not any(line.startswith("State:") and "Z" in line.split()[1] for line in f)  # a zombie has exited
    except FileNotFoundError:
        return False


def _orphan_after_parent_kill(tmp_path, mode: str, wait: float) -> tuple[int, bool]:
    script = tmp_path / "parent.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), mode], stdout=subprocess.PIPE, text=True)
    worker = int(proc.stdout.readline())
    assert _alive(worker)
    proc.send_signal(signal.SIGKILL)  # no cleanup in the parent: Pool.__exit__ never runs
    proc.wait()
    deadline = time.time() + wait
    while time.time() < deadline and _alive(worker):
        time.sleep(0.1)
    return worker, _alive(worker)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_watched_worker_exits_when_its_parent_is_killed(tmp_path):
    worker, alive = _orphan_after_parent_kill(tmp_path, "plain", wait=3.0)
    try:
        assert alive  # without the watch the orphan goes on (what the quickstart's Stage III workers did)
    finally:
        os.kill(worker, signal.SIGKILL)
    _, alive = _orphan_after_parent_kill(tmp_path, "watch", wait=10.0)
    assert not alive


def test_watch_parent_does_nothing_in_the_main_process():
    """A command run in-process (``himem collect --workers 1``) must outlive the shell that started it."""
    import threading

    from himem.workers import watch_parent

    watch_parent()
    assert not any(t.name == "himem-watch-parent" for t in threading.enumerate())
