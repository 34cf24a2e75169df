"""Worker processes that do not outlive their parent.

Every process pool in himem (collection, flow, evaluation, the quickstart's Stage III variants) is spawned. A pool
worker is terminated when its parent exits normally or by an exception (Ctrl-C included), but not when the parent is
killed (``kill``, SIGKILL, the OOM killer, a closed terminal): the workers then go on, each holding its data in
memory, and a Stage III worker keeps writing checkpoints into the directory that the resumed run is using.
``watch_parent()``, called in the worker (a pool initializer), ends the worker within ``interval`` seconds of its
parent's death. Outside a multiprocessing child it does nothing: a command run in-process (``himem collect
--workers 1`` calls the same initializer) must outlive the shell that started it (``nohup``).
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time


def watch_parent(interval: float = 1.0) -> None:
    """In a multiprocessing child, start a daemon thread that exits it (``os._exit(1)``) once its parent has gone."""
    if multiprocessing.parent_process() is None:  # the main process: its parent is a shell, not a pool owner
        return
    parent = os.getppid()

    def run() -> None:
        while True:
            if os.getppid() != parent:  # re-parented (to init or a subreaper): the parent is dead
                os._exit(1)
            time.sleep(interval)

    threading.Thread(target=run, name="himem-watch-parent", daemon=True).start()
