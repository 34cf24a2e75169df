"""A benchmark client's episodes over many workers: this process, spawned processes on this machine, or Ray actors.

A worker is ``factory(**kwargs)`` built once in its own process (a class importable by name: spawn and Ray import it
there), then ``run(unit)`` for every unit it is handed, one at a time, and ``close()``. The driver (the command's own
process) hands units out as workers free up (``Picker``) and receives every result, so one process writes the log:
a killed driver loses only the episodes in flight, and a re-run starts from what the log holds.

- ``InlinePool``: the worker in this process (``--workers 1``); its exceptions propagate as they are.
- ``LocalPool``: spawned processes, each single-threaded, its output in its own log file, ended within a second of
  the driver's death (``himem.workers.watch_parent``).
- ``RayPool``: one actor per worker (1 CPU each, spread over the nodes) on a Ray cluster; ``ray`` is imported only
  here, so the clients run without it.

A worker that raises or dies ends the run with a ``PoolError`` (one line: the worker, the unit, where its log is).
Imports no torch and, until a ``RayPool`` is built, no ray.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Hashable, Sequence
from multiprocessing.connection import wait as wait_ready
from pathlib import Path
from typing import Any

from himem.workers import watch_parent

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")
RAY_INSTALL = "make env-libero-ray (pip install -r envs/libero/requirements-ray.txt)"


class PoolError(SystemExit):
    """A worker failed or died, or the pool could not start: one line naming the worker, the unit and its log."""


def one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


def single_thread() -> None:
    """One thread per worker (numpy's BLAS, OpenMP): the workers already share the cores between them."""
    for k in THREAD_VARS:
        os.environ[k] = "1"


# ---- which unit goes where --------------------------------------------------------------------------------------------
class Picker:
    """Units grouped by a key (a task), handed out so a worker stays on its key: the next unit of the key it is on; else
    the first key nobody has started; else the key with the most units left, shared with the worker already on it.
    Each key's units go out in order. ``can_take(key)`` may hold a key back (collect: enough attempts are in flight).

    A worker then builds a key's env once for a run of its units; with K keys and N workers there are at most
    K + N - 1 builds, and no worker idles while a unit is left."""

    def __init__(self, groups: dict[Hashable, Sequence[Any]], can_take: Callable[[Hashable], bool] | None = None):
        self.left = {k: deque(v) for k, v in groups.items() if len(v)}
        self.order = list(self.left)
        self.started: set[Hashable] = set()
        self.on: dict[int, Hashable] = {}
        self.in_flight = dict.fromkeys(self.order, 0)
        self.can_take = can_take or (lambda k: True)

    def _open(self, k: Hashable) -> bool:
        return bool(self.left.get(k)) and self.can_take(k)

    def next(self, worker: int) -> tuple[Hashable, Any] | None:
        """(key, unit) for ``worker``, or None when nothing is left for it now."""
        k = self.on.get(worker)
        if k is None or not self._open(k):
            fresh = [k for k in self.order if k not in self.started and self._open(k)]
            shared = sorted((k for k in self.order if self._open(k)), key=lambda k: -len(self.left[k]))
            k = (fresh or shared or [None])[0]
        if k is None:
            return None
        self.on[worker] = k
        self.started.add(k)
        self.in_flight[k] += 1
        return k, self.left[k].popleft()

    def done(self, key: Hashable) -> None:
        self.in_flight[key] -= 1

    def empty(self) -> bool:
        return not any(self.left.values())


def drive(pool, picker: Picker, on_result: Callable[[Any, Any], None]) -> None:
    """Hand out units until none is left and every result is in; ``on_result(unit, result)`` as each arrives (in
    the driver, in arrival order). A worker with nothing to do waits: a held-back key may open again (collect)."""
    busy: dict[int, Hashable] = {}
    idle = list(pool.workers)
    while True:
        for w in list(idle):
            got = picker.next(w)
            if got is not None:
                busy[w] = got[0]
                pool.submit(w, got[1])
                idle.remove(w)
        if not busy:
            return
        w, unit, result = pool.wait()
        on_result(unit, result)
        picker.done(busy.pop(w))
        idle.append(w)


# ---- in this process ----------------------------------------------------------------------------------------------------
class InlinePool:
    """The worker in this process: ``--workers 1``, and what a run without workers does."""

    def __init__(self, factory: Callable[..., Any], kwargs: dict[str, Any]):
        self.worker = factory(**kwargs)
        self.workers = [0]
        self.unit: Any = None

    def submit(self, w: int, unit: Any) -> None:
        self.unit = unit

    def wait(self) -> tuple[int, Any, Any]:
        unit, self.unit = self.unit, None
        return 0, unit, self.worker.run(unit)

    def close(self, abort: bool = False) -> None:
        self.worker.close()

    def __enter__(self):
        return self

    def __exit__(self, kind, *a):
        self.close(abort=kind is not None)


# ---- spawned processes on this machine ------------------------------------------------------------------------------------
def _process_main(conn, log: str, factory: Callable[..., Any], kwargs: dict[str, Any]) -> None:
    """A spawned worker: stdout and stderr (native libraries' included) into ``log``; ("ready" | "ok", value) or
    ("error", one line) back on ``conn`` for the start and for each unit; exits at None, a closed pipe or a dead parent."""
    sys.stdout.flush()
    sys.stderr.flush()
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    print(f"---- worker pid {os.getpid()} started {time.strftime('%Y-%m-%d %H:%M:%S')}", flush=True)
    watch_parent()
    single_thread()
    try:
        worker = factory(**kwargs)
    except BaseException as e:  # noqa: BLE001 (an ArgumentError is a SystemExit: it goes back as one line too)
        traceback.print_exc()
        conn.send(("error", one_line(e)))
        return
    conn.send(("ready", {"pid": os.getpid()}))
    try:
        while True:
            try:
                unit = conn.recv()
            except EOFError:
                return
            if unit is None:
                return
            try:
                result = worker.run(unit)
            except BaseException as e:  # noqa: BLE001
                traceback.print_exc()
                conn.send(("error", one_line(e)))
                return
            conn.send(("ok", result))
    finally:
        worker.close()
        sys.stdout.flush()


def _exit_reason(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class LocalPool:
    """``n`` spawned processes, each running ``factory(**kwargs)``; worker k's output goes to ``log_dir/worker-k.log``."""

    def __init__(self, n: int, factory: Callable[..., Any], kwargs: dict[str, Any], log_dir: Path,
                 describe: Callable[[Any], str]):
        ctx = mp.get_context("spawn")
        log_dir.mkdir(parents=True, exist_ok=True)
        self.describe = describe
        self.logs = [log_dir / f"worker-{k}.log" for k in range(n)]
        self.conns, self.procs = [], []
        self.busy: dict[int, Any] = {}
        self.workers = list(range(n))
        try:
            for k in self.workers:
                parent, child = ctx.Pipe()
                p = ctx.Process(target=_process_main, args=(child, str(self.logs[k]), factory, kwargs),
                                name=f"himem-worker-{k}", daemon=True)
                p.start()
                child.close()
                self.conns.append(parent)
                self.procs.append(p)
            for k in self.workers:  # every worker built (its simulator, its connection) before the first unit
                self._recv(k, None)
        except BaseException:
            self.close(abort=True)
            raise

    def _recv(self, w: int, unit: Any) -> Any:
        what = "while starting" if unit is None else f"on {self.describe(unit)}"
        try:
            kind, value = self.conns[w].recv()
        except (EOFError, OSError):
            self.procs[w].join(5)
            raise PoolError(f"worker {w} {_exit_reason(self.procs[w].exitcode)} {what}; its log: {self.logs[w]}") from None
        if kind == "error":
            raise PoolError(f"worker {w} failed {what}: {value}; its log: {self.logs[w]}")
        return value

    def submit(self, w: int, unit: Any) -> None:
        self.busy[w] = unit
        try:
            self.conns[w].send(unit)
        except OSError:  # it died while it waited for a unit
            self._recv(w, unit)
            raise

    def wait(self) -> tuple[int, Any, Any]:
        """The next result of any busy worker; a worker's death (its pipe closes) raises ``PoolError``."""
        by_conn = {self.conns[w]: w for w in self.busy}
        ready = wait_ready(list(by_conn))
        w = by_conn[ready[0]]
        result = self._recv(w, self.busy[w])
        return w, self.busy.pop(w), result

    def close(self, abort: bool = False) -> None:
        for c in self.conns:
            try:
                if not abort:
                    c.send(None)
            except OSError:
                pass
        deadline = time.time() + (0 if abort else 30)
        for p in self.procs:
            p.join(max(0.0, deadline - time.time()))
            if p.is_alive():
                p.terminate()
                p.join(5)
        for c in self.conns:
            c.close()

    def __enter__(self):
        return self

    def __exit__(self, kind, *a):
        self.close(abort=kind is not None)


# ---- Ray ------------------------------------------------------------------------------------------------------------------
def parse_ray(address: str | None) -> str | None:
    """``--ray``: ``local`` (a fresh cluster on this machine), ``auto`` (the cluster this machine belongs to),
    ``ray://HOST:PORT`` (Ray Client) or ``HOST:PORT`` (a head node's GCS)."""
    if address is None or address in ("local", "auto") or address.startswith("ray://"):
        return address
    host, _, port = address.rpartition(":")
    if host and port.isdigit():
        return address
    raise PoolError(f"--ray: {address!r} is not a Ray address; give local (a fresh cluster here), auto (the cluster this "
                    "machine joined with `ray start`), ray://HOST:10001 (Ray Client) or HOST:6379 (the head's GCS)")


def import_ray():
    try:
        import ray
    except ImportError:
        raise PoolError(f"--ray: ray is not installed in this environment ({sys.executable}); install it with "
                        f"{RAY_INSTALL}") from None
    return ray


class _RayActor:
    """A worker as a Ray actor; errors come back as values, so a unit never retries on its own."""

    def __init__(self, factory: Callable[..., Any], kwargs: dict[str, Any]):
        single_thread()
        self.factory, self.kwargs, self.worker = factory, kwargs, None

    def start(self) -> tuple[str, Any]:
        import ray

        ctx = ray.get_runtime_context()
        info = {"pid": os.getpid(), "node": ray.util.get_node_ip_address(), "worker_id": ctx.get_worker_id()}
        try:
            self.worker = self.factory(**self.kwargs)
        except BaseException as e:  # noqa: BLE001
            traceback.print_exc()
            return "error", (one_line(e), info)
        return "ready", info

    def run(self, unit: Any) -> tuple[str, Any]:
        try:
            return "ok", self.worker.run(unit)
        except BaseException as e:  # noqa: BLE001
            traceback.print_exc()
            return "error", one_line(e)

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()


class RayPool:
    """``n`` actors (``n`` None: one per CPU of the cluster) on the Ray cluster at ``address``; ``local`` starts one
    here and shuts it down at close."""

    def __init__(self, address: str, n: int | None, factory: Callable[..., Any], kwargs: dict[str, Any],
                 describe: Callable[[Any], str], max_workers: int | None = None):
        address = parse_ray(address)
        ray = import_ray()
        self.ray, self.describe = ray, describe
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # nothing reported to Ray's servers
        if address.startswith("ray://"):
            ray.init(address=address, logging_level="ERROR")
        elif address == "local":
            ray.init(address="local", num_cpus=max(n or 0, os.cpu_count() or 1), include_dashboard=False,
                     log_to_driver=False, logging_level="ERROR")
        else:
            ray.init(address=address, log_to_driver=False, logging_level="ERROR")
        self.actors: list[Any] = []
        self.info: list[dict[str, Any]] = []
        self.busy: dict[int, tuple[Any, Any]] = {}
        try:
            cpus = int(ray.cluster_resources().get("CPU", 0))
            if n is None:
                n = max(1, cpus)
            if max_workers is not None:
                n = min(n, max_workers)
            if n > cpus:
                raise PoolError(f"--workers: {n} workers of 1 CPU each, but the Ray cluster at {address} has {cpus} "
                                f"CPUs; give --workers {cpus} or fewer, or add nodes (`ray start --address HEAD:6379`)")
            actor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0, scheduling_strategy="SPREAD")(_RayActor)
            self.actors = [actor.remote(factory, kwargs) for _ in range(n)]
            self.workers = list(range(n))
            refs = {a.start.remote(): k for k, a in enumerate(self.actors)}
            self.info = [{} for _ in self.actors]
            t0 = time.time()
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=60)
                if not ready:
                    print(f"[ray] {len(refs)} of {n} workers not started after {time.time() - t0:.0f} s (waiting for "
                          "CPUs on the cluster)", file=sys.stderr, flush=True)
                    continue
                k = refs.pop(ready[0])
                kind, value = self._get(k, ready[0], None)
                if kind == "error":
                    msg, self.info[k] = value
                    raise PoolError(f"worker {k} failed while starting: {msg}; its log: {self.log(k)}")
                self.info[k] = value
        except BaseException:
            self.close(abort=True)
            raise

    def log(self, w: int) -> str:
        i = self.info[w] if w < len(self.info) else {}
        if not i:
            return "Ray's worker logs (logs/worker-*.err in the Ray session directory, /tmp/ray/session_latest)"
        return (f"logs/worker-{i['worker_id']}-*.err in the Ray session directory (/tmp/ray/session_latest) on node "
                f"{i['node']} (pid {i['pid']})")

    def _get(self, w: int, ref: Any, unit: Any) -> tuple[str, Any]:
        what = "while starting" if unit is None else f"on {self.describe(unit)}"
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayError as e:  # the actor died (its process, or its node)
            raise PoolError(f"worker {w} died {what} ({one_line(e)}); its log: {self.log(w)}") from None

    def submit(self, w: int, unit: Any) -> None:
        self.busy[w] = (self.actors[w].run.remote(unit), unit)

    def wait(self) -> tuple[int, Any, Any]:
        by_ref = {ref: w for w, (ref, _) in self.busy.items()}
        ready, _ = self.ray.wait(list(by_ref), num_returns=1)
        w = by_ref[ready[0]]
        unit = self.busy[w][1]
        kind, value = self._get(w, ready[0], unit)
        if kind == "error":
            raise PoolError(f"worker {w} failed on {self.describe(unit)}: {value}; its log: {self.log(w)}")
        del self.busy[w]
        return w, unit, value

    def close(self, abort: bool = False) -> None:
        ray = self.ray
        try:
            if not abort and self.actors:
                ray.get([a.close.remote() for a in self.actors], timeout=60)
        except ray.exceptions.RayError:
            pass
        finally:
            for a in self.actors:
                ray.kill(a)
            ray.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, kind, *a):
        self.close(abort=kind is not None)
