"""The one message codec: msgpack maps with arrays as raw bytes + dtype + shape, strictly validated.

Decoding untrusted bytes either returns a typed message or raises :class:`ProtocolError` naming the field and
the problem. The size cap of the message kind is checked *before* msgpack sees the bytes; msgpack runs with
explicit limits and refuses extension types. Arrays never travel as nested lists.

Wire layout of every message: a msgpack map ``{"k": kind, "v": schema version, ...fields}``. An array field is
a map ``{"dtype": "<f4", "shape": [..], "data": <bin>}``.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1

#: dtypes allowed on the wire (little-endian, fixed size).
WIRE_DTYPES = {"<f2", "<f4", "<f8", "<i4", "<i8", "|u1", "<u2", "<u4", "<i2"}


class ProtocolError(ValueError):
    """A message could not be decoded or failed validation. ``field`` names the offending field."""

    def __init__(self, kind: str, field: str, problem: str) -> None:
        self.kind = kind
        self.field = field
        self.problem = problem
        super().__init__(f"{kind}.{field}: {problem}")


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack extension type {code} refused")


def pack(obj: dict[str, Any]) -> bytes:
    """msgpack-encode a plain dict (already converted by a message's ``to_wire``)."""
    return msgpack.packb(obj, use_bin_type=True)


def unpack(data: bytes | bytearray | memoryview, kind: str, max_bytes: int) -> dict[str, Any]:
    """Decode ``data`` to the top-level map of a ``kind`` message, refusing oversize or malformed input."""
    try:
        n = len(data)
    except TypeError as exc:
        raise ProtocolError(kind, "<payload>", f"not bytes ({type(data).__name__})") from exc
    if n > max_bytes:
        raise ProtocolError(kind, "<payload>", f"{n} bytes exceed the {max_bytes}-byte cap of this kind")
    if n == 0:
        raise ProtocolError(kind, "<payload>", "empty payload")
    try:
        obj = msgpack.unpackb(
            bytes(data),
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_bin_len=max_bytes,
            max_str_len=1 << 16,
            max_array_len=1 << 16,
            max_map_len=256,
            max_ext_len=0,
            ext_hook=_refuse_ext,
        )
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises many types on garbage: normalise them
        raise ProtocolError(kind, "<payload>", f"not a valid msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise ProtocolError(kind, "<payload>", f"top level must be a map, got {type(obj).__name__}")
    got = obj.get("k")
    if got != kind:
        raise ProtocolError(kind, "k", f"message kind {got!r} where {kind!r} was expected")
    if obj.get("v") != SCHEMA_VERSION:
        raise ProtocolError(kind, "v", f"schema version {obj.get('v')!r}, this build speaks {SCHEMA_VERSION}")
    return obj


def array_to_wire(a: np.ndarray, dtype: str) -> dict[str, Any]:
    """Encode an array as ``{"dtype", "shape", "data"}`` in the given wire dtype."""
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": np.dtype(dtype).str, "shape": list(a.shape), "data": a.tobytes()}


class Reader:
    """Typed, validating access to the fields of one decoded message map."""

    def __init__(self, kind: str, obj: dict[str, Any]) -> None:
        self.kind = kind
        self.obj = obj

    def err(self, field: str, problem: str) -> ProtocolError:
        return ProtocolError(self.kind, field, problem)

    def _get(self, field: str, optional: bool) -> Any:
        if field not in self.obj or self.obj[field] is None:
            if optional:
                return None
            raise self.err(field, "missing")
        return self.obj[field]

    def str(self, field: str, *, max_len: int = 256, pattern=None, choices=None, optional: bool = False):
        v = self._get(field, optional)
        if v is None:
            return None
        if not isinstance(v, str):
            raise self.err(field, f"must be a string, got {type(v).__name__}")
        if len(v) > max_len:
            raise self.err(field, f"longer than {max_len} characters")
        if choices is not None and v not in choices:
            raise self.err(field, f"unknown value {v!r}; expected one of {sorted(choices)}")
        if pattern is not None and not pattern.match(v):
            raise self.err(field, f"invalid value {v!r}")
        return v

    def int(self, field: str, *, lo: int | None = None, hi: int | None = None, optional: bool = False):
        v = self._get(field, optional)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(field, f"must be an integer, got {type(v).__name__}")
        if lo is not None and v < lo:
            raise self.err(field, f"{v} below minimum {lo}")
        if hi is not None and v > hi:
            raise self.err(field, f"{v} above maximum {hi}")
        return v

    def float(self, field: str, *, lo: float | None = None, hi: float | None = None, optional: bool = False):
        v = self._get(field, optional)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(field, f"must be a number, got {type(v).__name__}")
        v = float(v)
        if not math.isfinite(v):
            raise self.err(field, "must be finite (NaN or infinity refused)")
        if lo is not None and v < lo:
            raise self.err(field, f"{v} below minimum {lo}")
        if hi is not None and v > hi:
            raise self.err(field, f"{v} above maximum {hi}")
        return v

    def bool(self, field: str, *, optional: bool = False):
        v = self._get(field, optional)
        if v is None:
            return None
        if not isinstance(v, bool):
            raise self.err(field, f"must be a boolean, got {type(v).__name__}")
        return v

    def bytes(self, field: str, *, max_len: int, optional: bool = False):
        v = self._get(field, optional)
        if v is None:
            return None
        if not isinstance(v, bytes):
            raise self.err(field, f"must be binary, got {type(v).__name__}")
        if len(v) > max_len:
            raise self.err(field, f"{len(v)} bytes exceed {max_len}")
        return v

    def float_map(self, field: str, *, max_items: int = 32, optional: bool = True) -> dict[str, float] | None:
        v = self._get(field, optional)
        if v is None:
            return None
        if not isinstance(v, dict) or len(v) > max_items:
            raise self.err(field, f"must be a map of at most {max_items} entries")
        out: dict[str, float] = {}
        for k, x in v.items():
            if not isinstance(k, str) or len(k) > 64:
                raise self.err(field, "keys must be short strings")
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(float(x)):
                raise self.err(f"{field}.{k}", "must be a finite number")
            out[k] = float(x)
        return out

    def array(
        self,
        field: str,
        *,
        dtypes: set[str],
        shape: tuple[int | None, ...],
        max_dims: dict[int, int] | None = None,
        finite: bool = True,
        optional: bool = False,
    ) -> np.ndarray | None:
        """Decode an array field, checking dtype, rank, fixed dims (``None`` = free), caps and finiteness."""
        v = self._get(field, optional)
        if v is None:
            return None
        if not isinstance(v, dict) or set(v) != {"dtype", "shape", "data"}:
            raise self.err(field, "must be an array map {dtype, shape, data}")
        dt, shp, data = v["dtype"], v["shape"], v["data"]
        if not isinstance(dt, str) or dt not in WIRE_DTYPES or dt not in dtypes:
            raise self.err(field, f"dtype {dt!r} not allowed here; expected one of {sorted(dtypes)}")
        if not isinstance(shp, list) or len(shp) != len(shape):
            raise self.err(field, f"must have {len(shape)} dimensions, got shape {shp!r}")
        for i, (got, want) in enumerate(zip(shp, shape, strict=True)):
            if isinstance(got, bool) or not isinstance(got, int) or got < 0:
                raise self.err(field, f"bad shape {shp!r}")
            if want is not None and got != want:
                raise self.err(field, f"dimension {i} is {got}, expected {want}")
            if max_dims and i in max_dims and got > max_dims[i]:
                raise self.err(field, f"dimension {i} is {got}, above the maximum {max_dims[i]}")
        if not isinstance(data, bytes):
            raise self.err(field, "data must be binary")
        itemsize = np.dtype(dt).itemsize
        expected = int(np.prod(shp, dtype=np.int64)) * itemsize
        if expected != len(data):
            raise self.err(field, f"shape {shp} x {itemsize} B needs {expected} bytes, buffer has {len(data)}")
        a = np.frombuffer(data, dtype=np.dtype(dt)).reshape(shp)
        if finite and a.dtype.kind == "f" and a.size and not np.isfinite(a).all():
            raise self.err(field, "contains NaN or infinity")
        return a
