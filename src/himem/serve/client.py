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

    @classmethod
    def from_url(cls, url: str, timeout: float = 30.0) -> PolicyClient:
        """``ws://host:port`` -> a connected client (the form ``himem eval --policy`` takes)."""
        from urllib.parse import urlparse

        u = urlparse(url)
        if u.scheme != "ws" or not u.hostname or u.port is None:
            raise RemotePolicyError(f"policy server address {url!r}: expected ws://HOST:PORT (e.g. ws://127.0.0.1:8000)")
        return cls(u.hostname, u.port, timeout=timeout)

    @property
    def image_size(self) -> int | None:
        """The frame side the served policy expects (from its metadata; None if it did not say)."""
        s = self.metadata.get("image_size")
        return int(s) if s is not None else None

    def config_dict(self) -> dict[str, Any]:
        """The served policy's config as its metadata gives it (``config``), else the metadata itself."""
        cfg = self.metadata.get("config")
        return dict(cfg) if isinstance(cfg, dict) else {"remote_metadata": dict(self.metadata)}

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
