"""A store writer that the test steers by files, so a race test does not depend on how fast the machine is.

`append_gated(root, gate, seed, T)` runs in a spawned process. When the append writes its first array (inside its
temporary directory), it creates `gate/started` and then waits until `gate/go` exists. The test sees the write in
progress for as long as it needs, then either creates `go` (the append finishes) or kills the process (it never does).
"""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

STARTED, GO = "started", "go"


def append_gated(root: str, gate: str, seed: int, T: int) -> None:
    import himem.data.store as store_mod
    from himem.data.store import EpisodeStore
    from himem.data.synthetic import make_episode

    codec, gate_dir = store_mod._codec, Path(gate)

    def gated_codec():
        if not (gate_dir / STARTED).exists():
            (gate_dir / STARTED).touch()
            while not (gate_dir / GO).exists():
                time.sleep(0.01)
        return codec()

    store_mod._codec = gated_codec
    EpisodeStore(root).append(make_episode(T=T, size=16, seed=seed))


def start_gated_writer(root: Path, gate: Path, seed: int, T: int, timeout_s: float = 600.0) -> mp.Process:
    """Start `append_gated` and return once it is writing inside its temporary directory. A writer that exits first
    fails the test with its exit code; a machine too loaded to start a process in `timeout_s` fails it by name."""
    gate.mkdir(parents=True, exist_ok=True)
    # daemon: a test that fails before it releases or kills the writer does not leave pytest waiting on it at exit
    p = mp.get_context("spawn").Process(target=append_gated, args=(str(root), str(gate), seed, T), daemon=True)
    p.start()
    deadline = time.time() + timeout_s
    while not (gate / STARTED).exists():
        if not p.is_alive():
            raise AssertionError(f"the writer exited (exit code {p.exitcode}) before it wrote its first array")
        if time.time() > deadline:
            p.kill()
            raise AssertionError(f"the writer did not reach its first array in {timeout_s:.0f} s")
        time.sleep(0.01)
    return p


def release(gate: Path) -> None:
    (gate / GO).touch()
