"""``PolicyServer``: serve any Policy over websockets, one session per connection.

Protocol (every frame msgpack-numpy):
- on connect the server sends ``{"type": "metadata", "metadata": {...}}`` (the policy's metadata);
- ``{"type": "infer", "obs": {...}}`` -> ``{"type": "action", "action": ndarray, "server_timing": {"infer_ms", "queue_ms"}}``;
- ``{"type": "reset", "seed": int | None}`` -> ``{"type": "reset_ok", "server_timing": {...}}``;
- any error -> ``{"type": "error", "error": str, "traceback": str}`` (the connection stays open).
``GET /healthz`` answers 200 OK.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from himem.serve.msgpack_numpy import packb, unpackb

log = logging.getLogger(__name__)


class PolicyServer:
    def __init__(self, policy_factory: Callable[[], Any], metadata: dict[str, Any] | None = None,
                 host: str = "127.0.0.1", port: int = 8000, max_workers: int = 2):
        self.policy_factory = policy_factory  # called once per connection: sessions never share state
        self.metadata = dict(metadata or {})
        self.host, self.port = host, port
        self.pool = ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="himem-infer")
        self.sessions = 0

    @staticmethod
    def _health(connection, request):
        from websockets.http11 import Response  # noqa: F401

        if request.path == "/healthz":
            return connection.respond(200, "OK\n")
        return None

    async def _handler(self, ws) -> None:
        loop = asyncio.get_running_loop()
        policy = await loop.run_in_executor(self.pool, self.policy_factory)
        self.sessions += 1
        await ws.send(packb({"type": "metadata", "metadata": self.metadata}))
        async for raw in ws:
            t_recv = time.perf_counter()
            try:
                msg = unpackb(raw)
                kind = msg.get("type")
                if kind == "infer":
                    t0 = time.perf_counter()
                    action = await loop.run_in_executor(self.pool, policy.select_action, msg["obs"])
                    t1 = time.perf_counter()
                    reply = {"type": "action", "action": action,
                             "server_timing": {"infer_ms": (t1 - t0) * 1e3, "queue_ms": (t0 - t_recv) * 1e3}}
                elif kind == "reset":
                    t0 = time.perf_counter()
                    await loop.run_in_executor(self.pool, functools.partial(policy.reset, seed=msg.get("seed")))
                    reply = {"type": "reset_ok", "server_timing": {"reset_ms": (time.perf_counter() - t0) * 1e3}}
                else:
                    raise ValueError(f"unknown message type {kind!r}; expected 'infer' or 'reset'")
            except Exception as e:  # noqa: BLE001 (the client gets the traceback as data; the connection survives)
                reply = {"type": "error", "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
            await ws.send(packb(reply))

    async def serve_async(self, ready: asyncio.Event | None = None, stop: asyncio.Event | None = None) -> None:
        from websockets.asyncio.server import serve

        async with serve(self._handler, self.host, self.port, process_request=self._health, max_size=2**26) as srv:
            self.port = srv.sockets[0].getsockname()[1]  # resolved when port=0
            if ready is not None:
                ready.set()
            await (stop.wait() if stop is not None else asyncio.Future())

    def serve_forever(self) -> None:
        asyncio.run(self.serve_async())

    def start(self, timeout: float = 10.0) -> PolicyServer:
        """Serve from a background thread (tests, notebooks, an eval beside the server); returns once the port is
        bound (``self.port`` is then the real one, also for ``port=0``). ``stop()`` ends it."""
        import threading

        loop, ready = asyncio.new_event_loop(), threading.Event()
        self._loop, self._stop = loop, None

        def run() -> None:
            asyncio.set_event_loop(loop)
            bound, self._stop = asyncio.Event(), asyncio.Event()

            async def main() -> None:
                task = asyncio.ensure_future(self.serve_async(ready=bound, stop=self._stop))
                await bound.wait()
                ready.set()
                await task

            loop.run_until_complete(main())

        self._thread = threading.Thread(target=run, name="himem-policy-server", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise RuntimeError(f"policy server on {self.host}:{self.port} did not start within {timeout:g} s")
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """End a server started with ``start()``."""
        if getattr(self, "_thread", None) is None:
            return
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)
        self._thread = None

    def __enter__(self) -> PolicyServer:  # noqa: PYI034 - typing.Self needs Python 3.11; we support 3.10
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
