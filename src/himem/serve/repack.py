"""Observation keys at the edge (openpi's repack transforms): whatever a client sends -> the policy's observation.

A served policy reads ``{"images": {camera: (H, W, 3) uint8}, "proprio": (P,), "instruction": str}``. Clients that
speak another vocabulary are mapped here, never in model code. A mapping is ``SOURCE=TARGET`` pairs, where SOURCE is a
key of the client's flat observation dict and TARGET is ``images.<camera>``, ``proprio`` or ``instruction``:

    observation/image=images.front,observation/wrist_image=images.wrist,observation/state=proprio,prompt=instruction

That is the default for a policy whose cameras are ``front, wrist`` (openpi's LIBERO keys: the first camera is
``observation/image``, the second ``observation/wrist_image``). An observation that already has ``images`` passes
through unchanged; keys the mapping does not name are ignored, as openpi's transforms ignore them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

OPENPI_LIBERO_KEYS = ("observation/image", "observation/wrist_image")  # openpi's LIBERO camera keys, in order
TARGETS = ("proprio", "instruction")


class RepackError(ValueError):
    pass


def default_mapping(cameras: Sequence[str]) -> dict[str, str]:
    """openpi's LIBERO keys onto ``cameras`` (first two, in order), state and prompt."""
    m = {src: f"images.{cam}" for src, cam in zip(OPENPI_LIBERO_KEYS, cameras)}
    m.update({"observation/state": "proprio", "prompt": "instruction"})
    return m


def parse_mapping(spec: str, cameras: Sequence[str]) -> dict[str, str]:
    """``"SRC=TARGET,SRC=TARGET"`` -> {SRC: TARGET}; every TARGET checked against the policy's cameras."""
    out: dict[str, str] = {}
    for item in [x.strip() for x in spec.split(",") if x.strip()]:
        src, sep, dst = item.partition("=")
        if not sep or not src or not dst:
            raise RepackError(f"--obs-map {item!r}: expected SOURCE=TARGET, e.g. observation/image=images.{cameras[0] if cameras else 'front'}")
        if dst.startswith("images."):
            cam = dst[len("images."):]
            if cameras and cam not in cameras:
                raise RepackError(f"--obs-map {item!r}: the policy has no camera {cam!r}; its cameras: {', '.join(cameras)}")
        elif dst not in TARGETS:
            raise RepackError(f"--obs-map {item!r}: TARGET must be images.<camera>, proprio or instruction, got {dst!r}")
        out[src] = dst
    return out


class Repack:
    """Callable obs -> the policy's observation dict (see the module docstring)."""

    def __init__(self, mapping: dict[str, str]):
        self.mapping = dict(mapping)

    def __call__(self, obs: Any) -> dict[str, Any]:
        if not isinstance(obs, dict):
            raise RepackError(f"an observation must be a dict, got {type(obs).__name__}")
        if "images" in obs:
            return obs
        out: dict[str, Any] = {"images": {}}
        for src, dst in self.mapping.items():
            if src not in obs:
                continue
            if dst.startswith("images."):
                out["images"][dst[len("images."):]] = obs[src]
            else:
                out[dst] = obs[src]
        if not out["images"] and "proprio" not in out:
            raise RepackError(f"observation keys {sorted(obs)[:8]} match neither himem's (images, proprio, instruction) "
                              f"nor the server's mapping ({', '.join(self.mapping) or 'empty'}); start the server with "
                              "--obs-map SOURCE=TARGET,... for this client")
        return out
