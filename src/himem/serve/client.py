"""``PolicyClient``: the robot- or benchmark-side client of ``himem serve`` (numpy, websockets and msgpack; no torch).

It speaks openpi's protocol (see ``himem.serve.server``) and adds what a memory policy needs:

- ``reset(seed)`` ends the running episode and starts a new one on the server (``__ctrl__`` messages), so a memory
  bank never carries one episode into the next;
- ``select_action(obs)`` executes the served chunks through an ``ActionQueue`` built from the server's metadata
  (chunk, ``n_action_steps``, temporal ensemble, whether the model runs every step), so the actions are the ones the
  policy gives in-process;
- a reply that does not come within ``timeout`` ends the session (the connection is closed), so a late reply can
  never be taken for the next step's.
"""

from __future__ import annotations

import time
from typing import Any
from urllib.parse import urlparse

import numpy as np

from himem.policies.action_queue import ActionQueue
from himem.serve.msgpack_numpy import packb, unpackb

CTRL = "__ctrl__"


class RemotePolicyError(RuntimeError):
    pass


class PolicyClient:
    """Implements the Policy protocol (reset, select_action) and openpi's ``infer`` against a policy server."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, timeout: float = 30.0, api_key: str | None = None,
                 max_frame_bytes: int = 64 * 2**20):
        from websockets.sync.client import connect

        self.uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}:{port}"
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        try:
            self._conn = connect(self.uri, max_size=max_frame_bytes, open_timeout=timeout, compression=None,
                                 additional_headers=headers)
            self.ws = self._conn.__enter__()
        except Exception as e:  # noqa: BLE001 (websockets raises InvalidStatus / OSError / TimeoutError: one message)
            status = getattr(getattr(e, "response", None), "status_code", None)
            hint = {401: "the server wants an API key: pass api_key= (or --api-key)",
                    503: "the server's sessions are all in use"}.get(status, "is `himem serve` running there?")
            raise RemotePolicyError(f"cannot connect to {self.uri} ({type(e).__name__}: {e}); {hint}") from None
        self.timeout = timeout
        self.closed = False
        meta = self._recv()
        if not isinstance(meta, dict):
            raise RemotePolicyError(f"{self.uri}: the server's first frame is not a metadata dict ({type(meta).__name__})")
        self.metadata: dict[str, Any] = meta
        self.last_timing: dict[str, float] = {}
        self.in_episode = False
        self.actions = self._action_queue()

    @classmethod
    def from_url(cls, url: str, timeout: float = 30.0, api_key: str | None = None) -> PolicyClient:
        """``ws://host:port`` -> a connected client (the form ``himem eval --policy`` takes)."""
        u = urlparse(url)
        if u.scheme not in ("ws", "wss") or not u.hostname or u.port is None:
            raise RemotePolicyError(f"policy server address {url!r}: expected ws://HOST:PORT (e.g. ws://127.0.0.1:8000)")
        return cls(url, timeout=timeout, api_key=api_key)

    # ---- what the server said about its policy ----------------------------------------------------------------------
    @property
    def image_size(self) -> int | None:
        """The frame side the served policy expects (from its metadata; None if it did not say)."""
        s = self.metadata.get("image_size")
        return int(s) if s is not None else None

    def config_dict(self) -> dict[str, Any]:
        """The served policy's config as its metadata gives it (``config``), else the metadata itself."""
        cfg = self.metadata.get("config")
        return dict(cfg) if isinstance(cfg, dict) else {"remote_metadata": dict(self.metadata)}

    def _action_queue(self) -> ActionQueue:
        m = self.metadata
        chunk = int(m.get("action_horizon") or m.get("chunk") or 1)
        n = int(m.get("n_action_steps") or chunk)
        te = m.get("temporal_ensemble")
        return ActionQueue(chunk, min(n, chunk), None if te is None else float(te),
                           query_every_step=m.get("update_memory", "every_step") == "every_step")

    # ---- the wire -------------------------------------------------------------------------------------------------------
    def _recv(self) -> Any:
        try:
            reply = self.ws.recv(timeout=self.timeout)
        except TimeoutError:
            self.close()
            raise RemotePolicyError(f"{self.uri}: no reply within {self.timeout:g} s; the session is closed (its memory is "
                                    "gone), so no late reply can be taken for a later step; reconnect") from None
        except Exception as e:  # noqa: BLE001 (a closed connection: one message naming it)
            self.closed = True
            raise RemotePolicyError(f"{self.uri}: the connection ended ({type(e).__name__}: {e})") from None
        if isinstance(reply, str):  # openpi's error frame; the server closes with 1011 after it
            self.close()
            raise RemotePolicyError(f"{self.uri}: the policy server failed: {reply}")
        return unpackb(reply)

    def _call(self, msg: dict) -> dict:
        if self.closed:
            raise RemotePolicyError(f"{self.uri}: this session is closed; open a new PolicyClient")
        t0 = time.perf_counter()
        self.ws.send(packb(msg))
        reply = self._recv()
        if not isinstance(reply, dict):
            raise RemotePolicyError(f"{self.uri}: expected a dict reply, got {type(reply).__name__}")
        self.last_timing = dict(reply.get("server_timing", {}), roundtrip_ms=(time.perf_counter() - t0) * 1e3)
        return reply

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """openpi's call: one observation -> the policy's output (``{"actions": (H, A), "server_timing": ...}``)."""
        return self._call(obs)

    # ---- the Policy protocol ----------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """End the running episode (if any) and start a new one: the server's policy empties its memory."""
        if self.in_episode:
            self._call({CTRL: "episode_end"})
        self._call({CTRL: "episode_start", "seed": seed})
        self.in_episode = True
        self.actions.reset()

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        if not self.in_episode:
            self.reset()
        return self.actions.act(lambda: np.asarray(self.infer(obs)["actions"], np.float32))

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._conn.__exit__(None, None, None)
            except Exception:  # noqa: BLE001, S110 (closing a broken connection: nothing left to do)
                pass

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()
