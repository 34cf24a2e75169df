"""``PolicyClient``: a robot-side client; depends only on websockets, msgpack and numpy."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from himem.serve.msgpack_numpy import packb, unpackb


class RemotePolicyError(RuntimeError):
    pass


class PolicyClient:
    """Implements the Policy protocol (reset, select_action) against a PolicyServer."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, timeout: float = 30.0):
        from websockets.sync.client import connect

        self._conn = connect(f"ws://{host}:{port}", max_size=2**26, open_timeout=timeout)
        self.ws = self._conn.__enter__()
        hello = unpackb(self.ws.recv(timeout=timeout))
        if hello.get("type") != "metadata":
            raise RemotePolicyError(f"server did not send its metadata first (got {hello.get('type')!r})")
        self.metadata: dict[str, Any] = hello["metadata"]
        self.timeout = timeout
        self.last_timing: dict[str, float] = {}

    def _call(self, msg: dict) -> dict:
        t0 = time.perf_counter()
        self.ws.send(packb(msg))
        reply = unpackb(self.ws.recv(timeout=self.timeout))
        if reply.get("type") == "error":
            raise RemotePolicyError(f"{reply['error']}\n--- server traceback ---\n{reply['traceback']}")
        self.last_timing = dict(reply.get("server_timing", {}), roundtrip_ms=(time.perf_counter() - t0) * 1e3)
        return reply

    def reset(self, seed: int | None = None) -> None:
        self._call({"type": "reset", "seed": seed})

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        return np.asarray(self._call({"type": "infer", "obs": obs})["action"])

    def close(self) -> None:
        self._conn.__exit__(None, None, None)

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()
