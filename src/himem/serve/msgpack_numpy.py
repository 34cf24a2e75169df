"""msgpack with numpy arrays in openpi's encoding, the wire format of ``himem serve`` and every client.

An array travels as ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": [...]}`` and a numpy
scalar as ``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}``, exactly as ``openpi_client.msgpack_numpy``
writes them, so a stock openpi client and this module read each other's frames. Object, void and complex dtypes are
refused (openpi refuses them too; nothing falls back to pickle). Decoded arrays are writable copies: a view over the
message's bytes is read-only, which torch warns about on every frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np

_REFUSED_KINDS = "VOc"


def _default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise TypeError(f"cannot send numpy data of dtype {obj.dtype} (object, void and complex dtypes are refused)")
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "US":
            raise TypeError(f"cannot send numpy arrays of dtype {obj.dtype}; send a list of str instead")
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot serialize {type(obj).__name__}")


def _field(obj: dict, key: str) -> Any:
    for k in (key.encode(), key):
        if k in obj:
            return obj[k]
    raise ValueError(f"a numpy array or scalar in this frame has no {key!r} field")


def _hook(obj: dict) -> Any:
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        dtype = np.dtype(_field(obj, "dtype"))
        if dtype.kind in _REFUSED_KINDS:
            raise ValueError(f"refused an array of dtype {dtype} (object, void and complex dtypes are not accepted)")
        data, shape = _field(obj, "data"), tuple(int(s) for s in _field(obj, "shape"))
        n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if len(data) != n:
            raise ValueError(f"array of shape {shape} and dtype {dtype} needs {n} bytes, the frame holds {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        return np.dtype(_field(obj, "dtype")).type(_field(obj, "data"))
    return obj


def packb(obj: Any) -> bytes:
    import msgpack

    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    import msgpack

    return msgpack.unpackb(data, raw=False, object_hook=_hook, strict_map_key=False)
