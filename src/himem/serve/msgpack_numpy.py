"""msgpack with numpy arrays (dtype, shape, raw bytes), the wire format of server and client."""

from __future__ import annotations

from typing import Any

import numpy as np


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "OUSV":
            raise TypeError(f"cannot send numpy arrays of dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialize {type(obj).__name__}")


def _hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        # a writable copy: frombuffer over the message's bytes is read-only, which torch.from_numpy warns about
        return np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"dtype"])).reshape(obj[b"shape"]).copy()
    return obj


def packb(obj: Any) -> bytes:
    import msgpack

    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    import msgpack

    return _decode(msgpack.unpackb(data, raw=True, object_hook=_hook))


def _decode(obj: Any) -> Any:
    """Keys and strings come back as bytes with raw=True (needed for the ndarray marker); decode them."""
    if isinstance(obj, dict):
        return {(k.decode() if isinstance(k, bytes) else k): _decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v) for v in obj]
    if isinstance(obj, bytes):
        try:
            return obj.decode()
        except UnicodeDecodeError:
            return obj
    return obj
