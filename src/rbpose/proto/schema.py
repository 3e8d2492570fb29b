"""Message fields declared once: type, unit, bounds, array dtype and shape — and everything derived from that.

Each message field is a dataclass field made by :func:`wire` (its :class:`Spec` lives in the field's metadata).
From the declarations alone come the wire encoding (:func:`encode_fields`), the strict decoding with its
validation (:func:`decode_fields`; cross-field rules stay in each message's ``check`` hook), the protocol
document and the JSON Schemas (:func:`describe`, used by ``rbpose.proto.document``). The wire format is the one
of :mod:`rbpose.proto.codec`: a msgpack map per message, arrays as ``{dtype, shape, data}`` maps.

Array shapes name their dimensions: an int is fixed, ``None`` free, a string either another field (its value,
read first: ``("height", "width")``), ``len:<field>`` (that list field's length) or a symbol bound by the first
array that uses it (``"N"`` in ``best (N,)`` then ``support_sims (N, S)``).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from .codec import Reader, array_to_wire

__all__ = ["ID_PATTERN", "Spec", "wire", "specs", "encode_fields", "decode_fields", "describe"]

ID_PATTERN = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
"""Ids of cameras, tracks, objects, workers on the wire (and in key expressions): 1-64 of ``A-Za-z0-9_.-``."""

U63 = (1 << 63) - 1

KINDS = ("id", "text", "int", "float", "bool", "bytes", "float_map", "array", "names", "int_pair", "records")


@dataclass(frozen=True)
class Spec:
    """How one field travels. ``kind`` one of :data:`KINDS`:

    - ``id``: a string matching :data:`ID_PATTERN`; ``text``: a string of at most ``max_len`` characters, one of
      ``choices`` if given;
    - ``int`` / ``float``: within [``lo``, ``hi``] (floats finite); ``bool``; ``bytes``: at most ``max_len``;
    - ``float_map``: string keys (≤ 64 characters) to finite numbers, at most ``max_len`` entries;
    - ``array``: ``dtype`` on the wire (also accepted: ``accept``), ``shape`` (module docstring), ``max_dims``
      caps of free dimensions, NaN/inf refused; ``copy``: decoded as a writable float64 copy;
    - ``names``: a list of at most ``max_len`` ids; ``int_pair``: ``[a, b]`` positive ints up to ``hi``;
    - ``records``: a list of at most ``max_len`` maps with exactly the string fields ``record_keys``.

    ``optional``: may be missing or nil; ``when``: present only when that bool field is true (else omitted; both
    default to None in Python); ``since``: the schema revision that added the field — a later field is left
    out of the wire map while it has its default and read as its default when missing, so what older peers
    send and receive stays byte for byte the same;
    ``unit`` and ``doc`` for the protocol document.
    """

    kind: str
    doc: str = ""
    unit: str | None = None
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    max_len: int | None = None
    dtype: str | None = None
    accept: tuple[str, ...] = ()
    shape: tuple[int | str | None, ...] | None = None
    max_dims: tuple[tuple[int, int], ...] = ()
    copy: bool = False
    record_keys: tuple[str, ...] = ()
    optional: bool = False
    when: str | None = None
    since: int = 1

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown field kind {self.kind!r}")
        if self.kind == "array" and (self.dtype is None or self.shape is None):
            raise ValueError("an array field needs dtype and shape")

    @property
    def dtypes(self) -> set[str]:
        return {self.dtype, *self.accept} if self.dtype else set()


def wire(kind: str, doc: str = "", *, default: Any = dataclasses.MISSING, default_factory: Any = dataclasses.MISSING,
         **spec: Any) -> Any:
    """A dataclass field that travels as ``Spec(kind, doc, **spec)``; ``default`` / ``default_factory`` as for
    :func:`dataclasses.field` (an optional field defaults to None)."""
    s = Spec(kind, doc, **spec)
    if default is dataclasses.MISSING and default_factory is dataclasses.MISSING and (s.optional or s.when):
        default = None
    return dataclasses.field(default=default, default_factory=default_factory, metadata={"wire": s})


def specs(cls: type) -> list[tuple[str, Spec]]:
    """``(name, Spec)`` of every wire field of a message class, in declaration order."""
    return [(f.name, f.metadata["wire"]) for f in dataclasses.fields(cls) if "wire" in f.metadata]


def _default(cls: type, name: str) -> Any:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


# -- encoding -------------------------------------------------------------------------------------------------
def _to_wire(spec: Spec, v: Any) -> Any:
    if v is None:
        return None
    k = spec.kind
    if k == "int":
        return int(v)
    if k == "float":
        return float(v)
    if k == "bool":
        return bool(v)
    if k == "bytes":
        return bytes(v)
    if k == "float_map":
        return {str(a): float(b) for a, b in v.items()}
    if k == "array":
        return array_to_wire(np.asarray(v), spec.dtype)
    if k in ("names", "int_pair"):
        return [int(x) for x in v] if k == "int_pair" else list(v)
    if k == "records":
        return [dict(r) for r in v]
    return v


def _is_default(v: Any, default: Any) -> bool:
    if v is None or default is None:
        return v is None and default is None
    return not isinstance(v, np.ndarray) and v == default


def encode_fields(msg: Any) -> dict[str, Any]:
    """The wire map of a message's declared fields (``when`` fields only when their flag is true)."""
    out: dict[str, Any] = {}
    for name, spec in specs(type(msg)):
        if spec.when is not None and not getattr(msg, spec.when):
            continue
        v = getattr(msg, name)
        if spec.since > 1 and _is_default(v, _default(type(msg), name)):
            continue
        out[name] = _to_wire(spec, v)
    return out


# -- decoding -------------------------------------------------------------------------------------------------
def _list(r: Reader, name: str, spec: Spec, item_ok) -> list | None:
    v = r.obj.get(name)
    if v is None and spec.optional:
        return None
    if not isinstance(v, list) or len(v) > (spec.max_len or 1024) or not all(item_ok(x) for x in v):
        what = "{" + ", ".join(spec.record_keys) + "}" if spec.kind == "records" else "names"
        raise r.err(name, f"must be a list of at most {spec.max_len or 1024} {what}")
    return v


def _scalar(r: Reader, name: str, spec: Spec) -> Any:
    k, opt = spec.kind, spec.optional
    if k == "id":
        return r.str(name, pattern=ID_PATTERN, optional=opt)
    if k == "text":
        return r.str(name, max_len=spec.max_len or 256, choices=spec.choices, optional=opt)
    if k == "int":
        return r.int(name, lo=spec.lo, hi=spec.hi, optional=opt)
    if k == "float":
        return r.float(name, lo=spec.lo, hi=spec.hi, optional=opt)
    if k == "bool":
        return r.bool(name, optional=opt)
    if k == "bytes":
        return r.bytes(name, max_len=spec.max_len or 1 << 20, optional=opt)
    if k == "float_map":
        return r.float_map(name, max_items=spec.max_len or 32, optional=True)
    if k == "names":
        return _list(r, name, spec, lambda x: isinstance(x, str) and bool(ID_PATTERN.match(x)))
    if k == "records":
        keys = set(spec.record_keys)
        return _list(r, name, spec, lambda t: isinstance(t, dict) and set(t) == keys
                     and all(isinstance(v, str) and len(v) <= 64 for v in t.values()))
    if k == "int_pair":
        v = r.obj.get(name)
        if v is None and opt:
            return None
        if not (isinstance(v, list) and len(v) == 2
                and all(isinstance(x, int) and not isinstance(x, bool) and 0 < x <= (spec.hi or U63) for x in v)):
            raise r.err(name, "must be [width, height] positive integers")
        return (v[0], v[1])
    raise AssertionError(k)  # pragma: no cover - Spec checks the kind


def _array(r: Reader, name: str, spec: Spec, values: dict[str, Any], dims: dict[str, int]) -> np.ndarray | None:
    shape: list[int | None] = []
    bind: list[tuple[int, str]] = []
    for i, d in enumerate(spec.shape):
        if isinstance(d, str) and d.startswith("len:"):
            shape.append(len(values[d[4:]]))
        elif isinstance(d, str) and d in values:
            shape.append(int(values[d]))
        elif isinstance(d, str):
            shape.append(dims.get(d))
            if d not in dims:
                bind.append((i, d))
        else:
            shape.append(d)
    a = r.array(name, dtypes=spec.dtypes, shape=tuple(shape), max_dims=dict(spec.max_dims), optional=spec.optional)
    if a is not None:
        for i, d in bind:
            dims[d] = int(a.shape[i])
        if spec.copy:
            a = a.astype(np.float64)
    return a


def decode_fields(cls: type, r: Reader) -> dict[str, Any]:
    """The declared fields of ``cls`` read from ``r`` and checked against their specs: scalars first (array
    shapes may refer to them), then arrays in declaration order. Raises :class:`ProtocolError`."""
    values: dict[str, Any] = {}
    dims: dict[str, int] = {}
    declared = specs(cls)
    later = {name for name, spec in declared if spec.since > 1 and r.obj.get(name) is None}
    for name, spec in declared:
        if name in later:
            values[name] = _default(cls, name)
        elif spec.kind != "array" and (spec.when is None or values.get(spec.when)):
            values[name] = _scalar(r, name, spec)
    for name, spec in declared:
        if spec.kind == "array" and name not in later and (spec.when is None or values.get(spec.when)):
            values[name] = _array(r, name, spec, values, dims)
    return values


# -- the document ---------------------------------------------------------------------------------------------
_JSON_TYPES = {"id": "string", "text": "string", "int": "integer", "float": "number", "bool": "boolean",
               "bytes": "string", "float_map": "object", "names": "array", "int_pair": "array", "records": "array"}


def describe(cls: type) -> list[dict[str, Any]]:
    """One row per wire field of ``cls``: name, kind, type text, unit, bounds, optional / when, doc (for the
    protocol document and the JSON Schema)."""
    rows = []
    for name, s in specs(cls):
        if s.kind == "array":
            shape = "(" + ", ".join("?" if d is None else str(d).replace("len:", "len ") for d in s.shape) + ")"
            typ = f"array {s.dtype} {shape}" + (f" (also {', '.join(s.accept)})" if s.accept else "")
        elif s.kind == "id":
            typ = "string id (1-64 of A-Z a-z 0-9 _ . -)"
        elif s.kind == "text":
            typ = f"string, one of {', '.join(s.choices)}" if s.choices else f"string ≤ {s.max_len or 256} chars"
        elif s.kind == "records":
            typ = f"list of {{{', '.join(s.record_keys)}}} (strings ≤ 64 chars), ≤ {s.max_len or 1024}"
        elif s.kind == "names":
            typ = f"list of ids, ≤ {s.max_len or 1024}"
        else:
            typ = {"int": "int", "float": "float (finite)", "bool": "bool", "bytes": f"bin ≤ {s.max_len or 1 << 20} B",
                   "float_map": f"map string → finite float, ≤ {s.max_len or 32} entries",
                   "int_pair": "[int, int], positive"}[s.kind]
        bounds = ""
        if s.lo is not None or s.hi is not None:
            lo = "-∞" if s.lo is None else f"{s.lo:g}"
            hi = "2^63-1" if s.hi == U63 else ("∞" if s.hi is None else f"{s.hi:g}")
            bounds = f"[{lo}, {hi}]"
        if s.max_dims:
            bounds = ", ".join(f"dim {i} ≤ {n}" for i, n in s.max_dims)
        presence = f"when {s.when}" if s.when else ("optional (nil)" if s.optional else "required")
        if s.since > 1:
            presence += f"; since revision {s.since}: absent = its default"
        rows.append({"name": name, "kind": s.kind, "type": typ, "unit": s.unit or "", "bounds": bounds,
                     "presence": presence, "doc": s.doc, "json_type": "object" if s.kind == "array"
                     else _JSON_TYPES[s.kind], "spec": s})
    return rows

