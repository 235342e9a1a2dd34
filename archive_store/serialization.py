"""msgpack with numpy arrays, as maps `{"dtype": str, "shape": [int], "data": bytes}` (little-endian, C order)."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ARRAY_KEYS = frozenset(("dtype", "shape", "data"))


def encode_array(a: np.ndarray) -> dict:
    a = np.asarray(a, order="C")  # (np.ascontiguousarray would turn a 0-d array into shape [1])
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialize {type(obj).__name__}")


def pack(obj: Any) -> bytes:
    """msgpack bytes of `obj`; numpy arrays (at any depth) become array maps."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def _decode_arrays(obj: Any) -> Any:
    if isinstance(obj, dict):
        if obj.keys() == ARRAY_KEYS:
            return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"]).newbyteorder("<")).reshape(obj["shape"])
        return {k: _decode_arrays(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode_arrays(v) for v in obj]
    return obj


def unpack_trusted(data: bytes) -> Any:
    """Decode what this program wrote itself (journal, snapshots): array maps become numpy arrays.

    Network input goes through `services.archive.wire`, which validates every field instead.
    """
    return _decode_arrays(msgpack.unpackb(data, raw=False))


def jsonable(value: Any) -> Any:
    """`value` as plain JSON data: numpy arrays and scalars as lists and numbers, tuples as lists, and NaN and
    the infinities (which JSON has not) as null, at any depth."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value
