"""The archive service's wire format: msgpack maps, numpy arrays as `{dtype, shape, data}`, strictly checked.

Every decoding error is a `WireError` naming the field, which the server answers with INVALID_ARGUMENT.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import msgpack
import numpy as np

from archive_store.serialization import ARRAY_KEYS, encode_array, pack

SERVICE = "gacqd.archive.v1.Archive"  # the gRPC service: /SERVICE/METHOD
HEALTH_SERVICE = "grpc.health.v1.Health"  # standard gRPC health checking, served beside it
DEFAULT_MAX_MESSAGE_BYTES = 256 * 2**20  # both ends' message limit unless configured (genotype batches)
ALLOWED_DTYPES = frozenset(("float32", "float64", "int8", "int32", "int64", "uint8", "uint32", "bool"))
__all__ = ["DEFAULT_MAX_MESSAGE_BYTES", "HEALTH_SERVICE", "SERVICE", "WireError", "Message", "decode", "encode",
           "encode_array", "pack"]


class WireError(ValueError):
    """A malformed request; the message names the field and what was expected."""

    def __init__(self, field: str, message: str):
        super().__init__(f"field '{field}': {message}")
        self.field = field


def encode(obj: Any) -> bytes:
    return pack(obj)


def decode(data: bytes, method: str) -> Message:
    """Parse a request body into a `Message` (a map), or raise WireError."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as err:  # noqa: BLE001 - msgpack raises several types for malformed input
        raise WireError("request", f"malformed msgpack ({type(err).__name__})") from None
    if not isinstance(obj, dict):
        raise WireError("request", f"must be a map, got {type(obj).__name__}")
    odd = next((k for k in obj if not isinstance(k, str)), None)
    if odd is not None:
        raise WireError("request", f"map keys must be strings, got a {type(odd).__name__} key {odd!r:.40}")
    return Message(obj, method)


class Message:
    """A decoded request; typed accessors validate each field and track which were read."""

    def __init__(self, fields: dict, method: str):
        self.fields, self.method, self._read = fields, method, set()

    def _get(self, name: str, required: bool):
        self._read.add(name)
        if name not in self.fields or self.fields[name] is None:
            if required:
                raise WireError(name, f"is required by {self.method}")
            return None
        return self.fields[name]

    def done(self) -> None:
        """Refuse fields the method does not know (a typo must not be silently ignored)."""
        extra = sorted(set(self.fields) - self._read)
        if extra:
            raise WireError(extra[0], f"is not a field of {self.method}")

    def array(self, name: str, dtype: str, shape: Sequence[int | None], required: bool = True,
              finite: bool = False) -> np.ndarray | None:
        """A `{dtype, shape, data}` array of exactly `dtype` whose shape matches (None: any size)."""
        value = self._get(name, required)
        if value is None:
            return None
        if not isinstance(value, dict) or value.keys() != ARRAY_KEYS:
            raise WireError(name, "must be an array map with keys dtype, shape, data")
        got_dtype, got_shape, data = value["dtype"], value["shape"], value["data"]
        if not isinstance(got_dtype, str) or got_dtype not in ALLOWED_DTYPES:
            raise WireError(name, f"dtype must be one of {sorted(ALLOWED_DTYPES)}, got {got_dtype!r}")
        if got_dtype != dtype:
            raise WireError(name, f"must be {dtype}, got {got_dtype}")
        if (not isinstance(got_shape, list) or any(not isinstance(n, int) or isinstance(n, bool) or n < 0
                                                   for n in got_shape)):
            raise WireError(name, f"shape must be a list of non-negative integers, got {got_shape!r}")
        expected = "[" + ", ".join("B" if n is None else str(n) for n in shape) + "]"
        if len(got_shape) != len(shape) or any(e is not None and e != g for e, g in zip(shape, got_shape)):
            raise WireError(name, f"shape must be {expected}, got {got_shape}")
        if not isinstance(data, bytes):
            raise WireError(name, "data must be bytes")
        itemsize = np.dtype(dtype).itemsize
        if len(data) != math.prod(got_shape) * itemsize:
            raise WireError(name, f"data has {len(data)} bytes, shape {got_shape} of {dtype} needs "
                                  f"{math.prod(got_shape) * itemsize}")
        array = np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<")).reshape(got_shape)
        if finite and not np.all(np.isfinite(array)):
            raise WireError(name, "must be finite (no NaN or inf)")
        return array

    def int(self, name: str, default: int | None = None, low: int | None = None, high: int | None = None) -> int | None:
        value = self._get(name, default is None)
        if value is None:
            return default
        if not isinstance(value, int) or isinstance(value, bool):
            raise WireError(name, f"must be an integer, got {type(value).__name__}")
        if (low is not None and value < low) or (high is not None and value > high):
            raise WireError(name, f"must be in [{low}, {high}], got {value}")
        return value

    def float(self, name: str, default: float, low: float, high: float) -> float:
        value = self._get(name, False)
        if value is None:
            return default
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not low <= value <= high:
            raise WireError(name, f"must be a number in [{low}, {high}], got {value!r}")
        return float(value)

    def bool(self, name: str, default: bool) -> bool:
        value = self._get(name, False)
        if value is None:
            return default
        if not isinstance(value, bool):
            raise WireError(name, f"must be true or false, got {type(value).__name__}")
        return value

    def str(self, name: str, choices: Sequence[str] | None = None, default: str | None = None,
            max_length: int = 256) -> str:
        value = self._get(name, default is None)
        if value is None:
            return default
        if not isinstance(value, str) or not 0 < len(value) <= max_length:
            raise WireError(name, f"must be a string of 1 to {max_length} characters")
        if choices is not None and value not in choices:
            raise WireError(name, f"must be one of {list(choices)}, got {value!r}")
        return value
