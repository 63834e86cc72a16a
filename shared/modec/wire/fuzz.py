"""Hostile payloads for every message on the wire, as hypothesis strategies.

Each strategy starts from a valid message built with the real models and breaks it in one way (a
*family*: random bytes, a truncated message, a huge declared length, NaN in an array, ...), so a
schema change carries the fuzzer along. What a receiver must do with every one of them: drop it,
count it, log a warning naming the reason, and keep serving (``tests/shared/wire/
test_fuzz_receivers.py`` checks each receiver in-process, ``modec fuzz`` the running services).

Replayed and out-of-order transition batches are sequences rather than single payloads:
:func:`arrival_orders` draws the order in which a stream's batches arrive.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from hypothesis.strategies import SearchStrategy

from modec.transitions import TransitionSpec
from modec.wire.arrays import ALLOWED_DTYPES
from modec.wire.codec import encode
from modec.wire.keys import actor_id_of
from modec.wire.models import Message, TransitionBatch

FAMILIES: tuple[str, ...] = (
    "random_bytes",  # any bytes at all
    "not_a_map",  # valid msgpack whose top level is not a map
    "wrong_field",  # a field holding a value no field type accepts
    "missing_field",  # a required field left out
    "extra_field",  # a field the model does not have
    "truncated",  # a valid message cut short
    "deep_nesting",  # arrays or maps nested up to max_depth deep (and around 1000: Python's recursion limit)
    "huge_length",  # a bin32 / str32 / array32 / map32 / ext32 header declaring more than follows
    "oversize",  # more bytes than the message type's cap (only for caps up to 1 MiB)
    "schema_version",  # another or no schema version
    "kind",  # another or no kind tag
    "array",  # an Array field with a wrong dtype, shape or byte length
    "non_finite",  # NaN or infinity in a float field, a float array or a float tensor
    "tensors",  # safetensors bytes that are not valid, or for another network
    "actor_id",  # the payload's actor id differs from the key's
)
"""Every way :func:`hostile` breaks a message; a family that does not apply to a model is skipped."""

OVERSIZE_MAX_CAP = 1 << 20
ARRAY_KEYS = frozenset({"dtype", "shape", "data"})
FieldPath = tuple[str, ...]


@dataclass(frozen=True)
class Hostile:
    """One hostile payload: the family it belongs to and what exactly was broken."""

    family: str
    detail: str
    payload: bytes


# ---------------------------------------------------------------------------- the wire form


def wire_form(message: Message) -> dict[str, Any]:
    """The map ``encode`` packs (arrays as their dtype / shape / data maps)."""
    return message.model_dump(mode="python")


def _paths(tree: dict[str, Any], prefix: FieldPath = ()) -> list[tuple[FieldPath, Any]]:
    """Every (path, value) below ``tree``; an array's wire map is a leaf."""
    out: list[tuple[FieldPath, Any]] = []
    for name, value in tree.items():
        path = (*prefix, name)
        out.append((path, value))
        if isinstance(value, dict) and set(value) != ARRAY_KEYS:
            out.extend(_paths(value, path))
    return out


def _is_array(value: Any) -> bool:
    return isinstance(value, dict) and set(value) == ARRAY_KEYS


def _replaced(tree: dict[str, Any], path: FieldPath, value: Any) -> dict[str, Any]:
    """A copy of ``tree`` with the value at ``path`` replaced (the rest shared, not copied)."""
    head, *rest = path
    return {**tree, head: _replaced(tree[head], tuple(rest), value) if rest else value}


def _removed(tree: dict[str, Any], path: FieldPath) -> dict[str, Any]:
    head, *rest = path
    if not rest:
        return {k: v for k, v in tree.items() if k != head}
    return {**tree, head: _removed(tree[head], tuple(rest))}


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _map_header(n: int) -> bytes:
    return (
        bytes([0x80 | n])
        if n < 16
        else (b"\xde" + struct.pack(">H", n) if n < 1 << 16 else b"\xdf" + struct.pack(">I", n))
    )


def _pack_with(tree: dict[str, Any], path: FieldPath, raw: bytes) -> bytes:
    """``tree`` packed as msgpack with the bytes ``raw`` standing for the value at ``path``."""
    head, *rest = path
    items = [*tree.items(), *([(head, None)] if head not in tree else [])]
    parts = [_map_header(len(items))]
    for name, value in items:
        parts.append(_pack(name))
        if name == head:
            parts.append(_pack_with(value if isinstance(value, dict) else {}, tuple(rest), raw) if rest else raw)
        else:
            parts.append(_pack(value))
    return b"".join(parts)


def _pathname(path: FieldPath) -> str:
    return ".".join(path)


# ---------------------------------------------------------------------------- the families


def _random_bytes() -> SearchStrategy[Hostile]:
    return st.binary(max_size=512).map(lambda b: Hostile("random_bytes", f"{len(b)} random bytes", b))


def _not_a_map(wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    values = st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**63), 2**64 - 1),
        st.floats(),
        st.text(max_size=32),
        st.binary(max_size=32),
        st.lists(st.integers(-(2**31), 2**31), max_size=8),
        st.just(list(wire.values())),
    )
    return values.map(lambda v: Hostile("not_a_map", f"top level {type(v).__name__}", _pack(v)))


# values no field type accepts: a list holding nil is not a str, number, bytes, bool, map or array map
UNACCEPTABLE = ([None], {"\x00": [None]}, [[], {}])


def _wrong_field(wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    paths = [p for p, _ in _paths(wire)]
    return st.tuples(st.sampled_from(paths), st.sampled_from(UNACCEPTABLE)).map(
        lambda t: Hostile("wrong_field", f"{_pathname(t[0])} = {t[1]!r}", _pack(_replaced(wire, t[0], t[1])))
    )


def _missing_field(model: type[Message], wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    required = sorted({n for n, f in model.model_fields.items() if f.is_required()} | {"kind", "schema_version"})
    return st.sampled_from(required).map(
        lambda name: Hostile("missing_field", f"no {name}", _pack(_removed(wire, (name,))))
    )


def _extra_field(model: type[Message], wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    names = st.text(min_size=1, max_size=16).filter(lambda n: n not in model.model_fields)
    values = st.one_of(st.none(), st.integers(0, 10), st.text(max_size=8))
    return st.tuples(names, values).map(
        lambda t: Hostile("extra_field", f"extra field {t[0]!r}", _pack({**wire, t[0]: t[1]}))
    )


def _truncated(encoded: bytes) -> SearchStrategy[Hostile]:
    return st.integers(0, len(encoded) - 1).map(
        lambda n: Hostile("truncated", f"{n} of {len(encoded)} bytes", encoded[:n])
    )


def _nesting(container: str, depth: int) -> bytes:
    # built as bytes: msgpack.packb itself refuses to pack objects this deep
    return (b"\x91" if container == "array" else b"\x81\xa1k") * depth + b"\xc0"


def _deep_nesting(wire: dict[str, Any], max_depth: int) -> SearchStrategy[Hostile]:
    paths = [p for p, _ in _paths(wire)]
    where = st.one_of(st.just(()), st.sampled_from(paths), st.just(("zz_nested",)))

    def build(t: tuple[str, int, FieldPath]) -> Hostile:
        container, depth, path = t
        raw = _nesting(container, depth)
        payload = _pack_with(wire, path, raw) if path else raw
        return Hostile("deep_nesting", f"{container}s {depth} deep at {_pathname(path) or 'top'}", payload)

    # around 1000 deep: Python's recursion limit, just under msgpack's own nesting limit (1024)
    depth = st.one_of(st.integers(2, max_depth), st.integers(min(990, max_depth), min(1030, max_depth)))
    return st.tuples(st.sampled_from(["array", "map"]), depth, where).map(build)


HUGE_HEADERS = {"bin32": b"\xc6", "str32": b"\xdb", "array32": b"\xdd", "map32": b"\xdf", "ext32": b"\xc9"}


def _huge_length(wire: dict[str, Any], encoded: bytes) -> SearchStrategy[Hostile]:
    paths = [p for p, _ in _paths(wire)]
    arrays = [(*p, "data") for p, v in _paths(wire) if _is_array(v)]
    where = st.one_of(st.just(()), st.sampled_from(paths), *([st.sampled_from(arrays)] if arrays else []))
    # more than the whole payload: the unpacker runs out of bytes whatever follows the header
    length = st.one_of(st.sampled_from([2**32 - 1, 2**31]), st.integers(len(encoded) + 64, 2**32 - 1))

    def build(t: tuple[str, int, bytes, FieldPath]) -> Hostile:
        name, declared, tail, path = t
        raw = HUGE_HEADERS[name] + struct.pack(">I", declared) + (b"\x01" if name == "ext32" else b"") + tail
        payload = _pack_with(wire, path, raw) if path else raw
        return Hostile("huge_length", f"{name} of {declared} at {_pathname(path) or 'top'}", payload)

    return st.tuples(st.sampled_from(sorted(HUGE_HEADERS)), length, st.binary(max_size=16), where).map(build)


def _oversize(encoded: bytes, cap: int) -> SearchStrategy[Hostile]:
    return st.integers(1, 4096).map(
        lambda k: Hostile("oversize", f"{cap + k} bytes, cap {cap}", encoded + b"\xc0" * (cap + k - len(encoded)))
    )


def _schema_version(model: type[Message], wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    ours = model.SCHEMA_VERSION
    versions = st.one_of(
        st.integers(-(2**63), 2**64 - 1).filter(lambda v: v != ours),
        st.sampled_from([float(ours), True, False, None, str(ours), [ours]]),
        st.text(max_size=8),
    )
    changed = versions.map(
        lambda v: Hostile("schema_version", f"schema_version {v!r}", _pack({**wire, "schema_version": v}))
    )
    missing = st.just(Hostile("schema_version", "no schema_version", _pack(_removed(wire, ("schema_version",)))))
    return st.one_of(changed, missing)


def _kind(model: type[Message], wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    others = sorted({m.KIND for m in _models()} - {model.KIND})
    kinds = st.one_of(
        st.sampled_from(others),
        st.text(max_size=24).filter(lambda k: k != model.KIND),
        st.sampled_from([None, 0, model.KIND.encode(), model.KIND.upper(), [model.KIND]]),
    )
    changed = kinds.map(lambda k: Hostile("kind", f"kind {k!r}", _pack({**wire, "kind": k})))
    missing = st.just(Hostile("kind", "no kind", _pack(_removed(wire, ("kind",)))))
    return st.one_of(changed, missing)


def _models() -> list[type[Message]]:
    found, todo = [], list(Message.__subclasses__())
    while todo:
        model = todo.pop()
        found.append(model)
        todo.extend(model.__subclasses__())
    return found


REFUSED_DTYPES = ("|O", "<U4", "|S3", "|V8", "<M8[s]", "<m8[ns]", "<c8", "<c16", "float128", "", "bogus", "<f3")
BAD_SHAPE_VALUES = (-1, 2**31, 2**63, 1.5, "3", None, [2])
OVERFLOW_SHAPES = ([2**30] * 3, [2**30] * 3 + [0], [2**31 - 1] * 8, [0, 2**31 - 1] * 4, [1] * 9, [2**31 - 1] * 3)


def _array(wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    arrays = [(p, v) for p, v in _paths(wire) if _is_array(v)]

    def one(path: FieldPath, array: dict[str, Any]) -> SearchStrategy[Hostile]:
        dtype = np.dtype(array["dtype"])
        shape, data = list(array["shape"]), array["data"]
        count = math.prod(shape)
        name = _pathname(path)

        def made(detail: str, **fields: Any) -> Hostile:
            return Hostile("array", f"{name}: {detail}", _pack(_replaced(wire, path, {**array, **fields})))

        other = sorted(n for n in ALLOWED_DTYPES if n != dtype.name)
        reshaped = [[*shape, 1], [1, *shape]] + ([[*shape[:-2], shape[-2] * shape[-1]]] if len(shape) >= 2 else [])
        options = [
            st.sampled_from(REFUSED_DTYPES).map(lambda d: made(f"dtype {d!r}", dtype=d)),
            st.sampled_from([1, None, [array["dtype"]], b"<f4"]).map(lambda d: made(f"dtype {d!r}", dtype=d)),
            # an allowed dtype, the bytes resized to fit it: only the dtype is wrong
            st.sampled_from(other).map(
                lambda n: made(
                    f"dtype {n} for {dtype.name}",
                    dtype=np.dtype(n).str,
                    data=bytes(count * np.dtype(n).itemsize),
                )
            ),
            # the same elements in another shape
            st.sampled_from(reshaped).map(lambda s: made(f"shape {s} for {shape}", shape=s)),
            # a shape the bytes do not fill
            st.tuples(st.integers(0, len(shape)), st.integers(1, 1000)).map(
                lambda t: made(
                    f"shape {_grown(shape, *t)}, bytes of {shape}",
                    shape=_grown(shape, *t),
                )
            ),
            st.tuples(st.integers(0, max(len(shape) - 1, 0)), st.sampled_from(BAD_SHAPE_VALUES)).map(
                lambda t: made(f"shape value {t[1]!r}", shape=_set(shape, *t))
            ),
            st.sampled_from(OVERFLOW_SHAPES).map(lambda s: made(f"shape {s}", shape=s, data=b"")),
            st.sampled_from([None, {}, "3", 3]).map(lambda s: made(f"shape {s!r}", shape=s)),
            st.integers(1, 64).map(lambda k: made(f"{k} bytes too many", data=data + bytes(k))),
            st.sampled_from(["text", [1, 2], None]).map(lambda d: made(f"data {type(d).__name__}", data=d)),
            st.sampled_from(sorted(ARRAY_KEYS)).map(
                lambda k: Hostile("array", f"{name}: no {k}", _pack(_removed(wire, (*path, k))))
            ),
            st.just(Hostile("array", f"{name}: extra key", _pack(_replaced(wire, path, {**array, "order": "C"})))),
        ]
        if data:
            options.append(
                st.integers(1, len(data)).map(lambda k: made(f"{k} bytes short", data=data[: len(data) - k]))
            )
        return st.one_of(options)

    return st.sampled_from(arrays).flatmap(lambda pa: one(*pa))


def _grown(shape: list[int], axis: int, by: int) -> list[int]:
    if axis == len(shape):
        return [*shape, by + 1]
    return [*shape[:axis], shape[axis] + by, *shape[axis + 1 :]]


def _set(shape: list[Any], axis: int, value: Any) -> list[Any]:
    return [value] if not shape else [*shape[:axis], value, *shape[axis + 1 :]]


NON_FINITE = (math.nan, math.inf, -math.inf)


def _float_arrays(wire: dict[str, Any]) -> list[tuple[FieldPath, dict[str, Any]]]:
    return [(p, v) for p, v in _paths(wire) if _is_array(v) and np.dtype(v["dtype"]).kind == "f" and v["data"]]


def _float_fields(wire: dict[str, Any]) -> list[FieldPath]:
    return [p for p, v in _paths(wire) if isinstance(v, float)]


def _non_finite(wire: dict[str, Any], tensors: list[FieldPath]) -> SearchStrategy[Hostile]:
    options: list[SearchStrategy[Hostile]] = []
    fields = _float_fields(wire)
    if fields:
        options.append(
            st.tuples(st.sampled_from(fields), st.sampled_from(NON_FINITE)).map(
                lambda t: Hostile("non_finite", f"{_pathname(t[0])} = {t[1]}", _pack(_replaced(wire, t[0], t[1])))
            )
        )
    arrays = _float_arrays(wire)
    if arrays:

        def poisoned(t: tuple[tuple[FieldPath, dict[str, Any]], int, float]) -> Hostile:
            (path, array), index, value = t
            values = np.frombuffer(array["data"], dtype=np.dtype(array["dtype"])).copy()
            values[index % values.size] = value
            detail = f"{_pathname(path)}[{index % values.size}] = {value}"
            return Hostile("non_finite", detail, _pack(_replaced(wire, path, {**array, "data": values.tobytes()})))

        options.append(
            st.tuples(st.sampled_from(arrays), st.integers(0, 2**31), st.sampled_from(NON_FINITE)).map(poisoned)
        )
    for path in tensors:
        options.append(
            st.tuples(st.integers(0, 2**31), st.sampled_from(NON_FINITE)).map(
                lambda t, path=path: _poisoned_tensors(wire, path, *t)
            )
        )
    return st.one_of(options)


# ---------------------------------------------------------------------------- safetensors


def _safetensors(data: Any) -> tuple[dict[str, Any], bytes] | None:
    """(header, tensor bytes) of safetensors ``data``, or None if it is not safetensors."""
    if not isinstance(data, bytes) or len(data) < 8:
        return None
    (n,) = struct.unpack("<Q", data[:8])
    try:
        header = json.loads(data[8 : 8 + n])
    except (ValueError, UnicodeDecodeError):
        return None
    return (header, data[8 + n :]) if isinstance(header, dict) else None


def _safetensors_bytes(header: dict[str, Any], body: bytes) -> bytes:
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw + body


SAFETENSORS_FLOATS = {"F16": np.float16, "F32": np.float32, "F64": np.float64}


def _poisoned_tensors(wire: dict[str, Any], path: FieldPath, index: int, value: float) -> Hostile:
    header, body = _safetensors(wire[path[0]])  # type: ignore[misc]
    floats = sorted(
        name
        for name, entry in header.items()
        if name != "__metadata__"
        and entry["dtype"] in SAFETENSORS_FLOATS
        and entry["data_offsets"][1] > entry["data_offsets"][0]
    )
    name = floats[index % len(floats)]
    entry = header[name]
    start, end = entry["data_offsets"]
    values = np.frombuffer(body[start:end], dtype=SAFETENSORS_FLOATS[entry["dtype"]]).copy()
    values[index % values.size] = value
    poisoned = body[:start] + values.tobytes() + body[end:]
    detail = f"{_pathname(path)}: {name}[{index % values.size}] = {value}"
    return Hostile("non_finite", detail, _pack(_replaced(wire, path, _safetensors_bytes(header, poisoned))))


def _tensor_fields(wire: dict[str, Any]) -> list[FieldPath]:
    """Top-level bytes fields that hold safetensors with at least one non-empty float tensor."""
    found = []
    for name, value in wire.items():
        parsed = _safetensors(value)
        if parsed is not None and any(
            k != "__metadata__" and e.get("dtype") in SAFETENSORS_FLOATS and e["data_offsets"][1] > e["data_offsets"][0]
            for k, e in parsed[0].items()
        ):
            found.append((name,))
    return found


def _tensors(wire: dict[str, Any], paths: list[FieldPath]) -> SearchStrategy[Hostile]:
    """Safetensors that do not load (detail "invalid") or load but fit another network ("mismatch")."""

    def one(path: FieldPath) -> SearchStrategy[Hostile]:
        data = wire[path[0]]
        header, body = _safetensors(data)  # type: ignore[misc]
        names = sorted(k for k in header if k != "__metadata__")
        name = _pathname(path)

        def made(detail: str, tensors: bytes) -> Hostile:
            return Hostile("tensors", f"{name}: {detail}", _pack(_replaced(wire, path, tensors)))

        return st.one_of(
            st.binary(min_size=8, max_size=256).map(lambda b: made("invalid: random bytes", b)),
            st.integers(8, len(data) - 1).map(lambda n: made(f"invalid: cut to {n} bytes", data[:n])),
            st.sampled_from([2**63, 2**32, len(data)]).map(
                lambda n: made(f"invalid: header length {n}", struct.pack("<Q", n) + data[8:])
            ),
            st.just(made("invalid: header not JSON", struct.pack("<Q", 8) + b"{{{{{{{{" + body)),
            st.sampled_from(names).map(
                lambda k: made(
                    f"mismatch: no {k}", _safetensors_bytes(_without(header, k, body), _dropped(header, k, body))
                )
            ),
            st.tuples(st.sampled_from(names), st.text(min_size=1, max_size=12).filter(lambda n: n not in header)).map(
                lambda t: made(f"mismatch: {t[0]} renamed {t[1]!r}", _safetensors_bytes(_renamed(header, *t), body))
            ),
        )

    return st.sampled_from(paths).flatmap(one)


def _renamed(header: dict[str, Any], old: str, new: str) -> dict[str, Any]:
    return {(new if k == old else k): v for k, v in header.items()}


def _without(header: dict[str, Any], name: str, body: bytes) -> dict[str, Any]:
    """The header without tensor ``name``, the later tensors' offsets moved down."""
    start, end = header[name]["data_offsets"]
    out = {}
    for k, entry in header.items():
        if k == name:
            continue
        if k != "__metadata__" and entry["data_offsets"][0] >= end:
            entry = {
                **entry,
                "data_offsets": [entry["data_offsets"][0] - (end - start), entry["data_offsets"][1] - (end - start)],
            }
        out[k] = entry
    return out


def _dropped(header: dict[str, Any], name: str, body: bytes) -> bytes:
    start, end = header[name]["data_offsets"]
    return body[:start] + body[end:]


# ---------------------------------------------------------------------------- actor ids


SAFE_ID = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789-_.", min_size=1, max_size=16)


def _actor_id(wire: dict[str, Any], key: str) -> SearchStrategy[Hostile]:
    ours = actor_id_of(key)
    ids = st.one_of(SAFE_ID, st.text(max_size=24), st.sampled_from(["", "*", "**", f"{ours}/x", ours.upper() + "x"]))
    return ids.filter(lambda a: a != ours).map(
        lambda a: Hostile("actor_id", f"actor_id {a!r} on {key}", _pack({**wire, "actor_id": a}))
    )


# ---------------------------------------------------------------------------- the strategy


def applicable(valid: Message, key: str | None = None) -> tuple[str, ...]:
    """The families that can break ``valid`` (on ``key``)."""
    wire = wire_form(valid)
    found = {"random_bytes", "not_a_map", "wrong_field", "missing_field", "extra_field", "truncated"}
    found |= {"deep_nesting", "huge_length", "schema_version", "kind"}
    if type(valid).max_bytes() <= OVERSIZE_MAX_CAP:
        found.add("oversize")
    if any(_is_array(v) for _, v in _paths(wire)):
        found.add("array")
    tensors = _tensor_fields(wire)
    if tensors:
        found.add("tensors")
    if _float_fields(wire) or _float_arrays(wire) or tensors:
        found.add("non_finite")
    if "actor_id" in wire and key is not None:
        found.add("actor_id")
    return tuple(f for f in FAMILIES if f in found)


def hostile(
    valid: Message,
    key: str | None = None,
    families: Collection[str] = FAMILIES,
    max_depth: int = 100_000,
) -> SearchStrategy[Hostile]:
    """Payloads that break ``valid`` in one of ``families`` (those that apply to it).

    ``key`` is where the payload will be put; it enables the actor-id family. Nesting goes at most
    ``max_depth`` deep. Some payloads decode (NaN tensors, another actor's id, another network's
    tensors): only the receiver can tell them, and it must.
    """
    unknown = set(families) - set(FAMILIES)
    if unknown:
        raise ValueError(f"unknown fuzz families {sorted(unknown)}; choose from {FAMILIES}")
    model = type(valid)
    wire, encoded = wire_form(valid), encode(valid)
    chosen = [f for f in applicable(valid, key) if f in families]
    if not chosen:
        raise ValueError(f"none of the families {sorted(families)} applies to a {model.KIND} message")
    tensors = _tensor_fields(wire)
    build = {
        "random_bytes": lambda: _random_bytes(),
        "not_a_map": lambda: _not_a_map(wire),
        "wrong_field": lambda: _wrong_field(wire),
        "missing_field": lambda: _missing_field(model, wire),
        "extra_field": lambda: _extra_field(model, wire),
        "truncated": lambda: _truncated(encoded),
        "deep_nesting": lambda: _deep_nesting(wire, max_depth),
        "huge_length": lambda: _huge_length(wire, encoded),
        "oversize": lambda: _oversize(encoded, model.max_bytes()),
        "schema_version": lambda: _schema_version(model, wire),
        "kind": lambda: _kind(model, wire),
        "array": lambda: _array(wire),
        "non_finite": lambda: _non_finite(wire, tensors),
        "tensors": lambda: _tensors(wire, tensors),
        "actor_id": lambda: _actor_id(wire, key or ""),
    }
    return st.one_of([build[f]() for f in chosen])


def arrival_orders(n: int) -> SearchStrategy[list[int]]:
    """The order in which a stream's batches 0 .. n-1 arrive: shuffled, with some replayed."""
    shuffled = st.permutations(range(n)).map(list)
    replayed = st.lists(st.integers(0, n - 1), min_size=1, max_size=3 * n)
    return st.one_of(shuffled, replayed, st.tuples(shuffled, replayed).map(lambda t: [*t[0], *t[1]]))


def replays(encoded: Sequence[bytes]) -> SearchStrategy[Hostile]:
    """Exact copies of batches the receiver already took: each must be refused as a duplicate."""
    return st.integers(0, len(encoded) - 1).map(lambda i: Hostile("replay", f"batch {i} again", encoded[i]))


def draw_examples(strategy: SearchStrategy[Any], n: int, seed: int = 0) -> list[Any]:
    """``n`` examples of ``strategy`` outside a test (what ``modec fuzz`` sends), reproducible by
    ``seed``. A family with fewer distinct payloads than ``n`` repeats them."""
    drawn: list[Any] = []

    @settings(
        max_examples=n,
        database=None,
        deadline=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @hypothesis_seed(seed)
    @given(strategy)
    def collect(example: Any) -> None:
        drawn.append(example)

    collect()
    return [drawn[i % len(drawn)] for i in range(n)] if drawn else []


def sample_batch(
    spec: TransitionSpec,
    actor_id: str,
    incarnation: str,
    seq: int,
    rows: int = 4,
    device: str = "orin",
    policy: str = "static",
    seed: int = 0,
    sent_at: float = 1.0,
) -> TransitionBatch:
    """A valid batch of ``spec``'s columns, filled with finite noise (counters non-negative)."""
    rng = np.random.default_rng(seed)
    columns = spec.allocate(rows)
    for name, array in columns.items():
        if array.dtype.kind == "f":
            noise = rng.standard_normal(array.shape)
            array[...] = np.abs(noise) if name.endswith("_ms") else noise
        elif array.dtype.kind == "b":
            array[...] = rng.random(array.shape) < 0.5
    columns["env_step"][:] = np.arange(seq * rows, (seq + 1) * rows)
    return TransitionBatch(
        actor_id=actor_id,
        incarnation=incarnation,
        device=device,
        policy=policy,
        seq=seq,
        sent_at=sent_at,
        columns=columns,
    )
