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

import math
import struct
from collections.abc import Collection, Sequence
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from hypothesis.strategies import SearchStrategy

from modec import global_rng
from modec.transitions import TransitionSpec
from modec.wire.arrays import ALLOWED_DTYPES
from modec.wire.codec import encode
from modec.wire.fuzz_form import (
    ARRAY_KEYS,
    FieldPath,
    Hostile,
    field_paths,
    is_array,
    pack,
    pack_with,
    pathname,
    removed,
    replaced,
    wire_form,
)
from modec.wire.fuzz_tensors import (
    poisoned_tensors,
    tensor_family,
    tensor_fields,
)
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
    return values.map(lambda v: Hostile("not_a_map", f"top level {type(v).__name__}", pack(v)))


# values no field type accepts: a list holding nil is not a str, number, bytes, bool, map or array map
UNACCEPTABLE: tuple[Any, ...] = ([None], {"\x00": [None]}, [[], {}])


def _wrong_field(wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    paths = [p for p, _ in field_paths(wire)]
    return st.tuples(st.sampled_from(paths), st.sampled_from(UNACCEPTABLE)).map(
        lambda t: Hostile("wrong_field", f"{pathname(t[0])} = {t[1]!r}", pack(replaced(wire, t[0], t[1])))
    )


def _missing_field(model: type[Message], wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    required = sorted({n for n, f in model.model_fields.items() if f.is_required()} | {"kind", "schema_version"})
    return st.sampled_from(required).map(
        lambda name: Hostile("missing_field", f"no {name}", pack(removed(wire, (name,))))
    )


def _extra_field(model: type[Message], wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    names = st.text(min_size=1, max_size=16).filter(lambda n: n not in model.model_fields)
    values = st.one_of(st.none(), st.integers(0, 10), st.text(max_size=8))
    return st.tuples(names, values).map(
        lambda t: Hostile("extra_field", f"extra field {t[0]!r}", pack({**wire, t[0]: t[1]}))
    )


def _truncated(encoded: bytes) -> SearchStrategy[Hostile]:
    return st.integers(0, len(encoded) - 1).map(
        lambda n: Hostile("truncated", f"{n} of {len(encoded)} bytes", encoded[:n])
    )


def _nesting(container: str, depth: int) -> bytes:
    # built as bytes: msgpack.packb itself refuses to pack objects this deep
    return (b"\x91" if container == "array" else b"\x81\xa1k") * depth + b"\xc0"


def _deep_nesting(wire: dict[str, Any], max_depth: int) -> SearchStrategy[Hostile]:
    paths = [p for p, _ in field_paths(wire)]
    where = st.one_of(st.just(()), st.sampled_from(paths), st.just(("zz_nested",)))

    def build(t: tuple[str, int, FieldPath]) -> Hostile:
        container, depth, path = t
        raw = _nesting(container, depth)
        payload = pack_with(wire, path, raw) if path else raw
        return Hostile("deep_nesting", f"{container}s {depth} deep at {pathname(path) or 'top'}", payload)

    # around 1000 deep: Python's recursion limit, just under msgpack's own nesting limit (1024)
    depth = st.one_of(st.integers(2, max_depth), st.integers(min(990, max_depth), min(1030, max_depth)))
    return st.tuples(st.sampled_from(["array", "map"]), depth, where).map(build)


HUGE_HEADERS = {"bin32": b"\xc6", "str32": b"\xdb", "array32": b"\xdd", "map32": b"\xdf", "ext32": b"\xc9"}


def _huge_length(wire: dict[str, Any], encoded: bytes) -> SearchStrategy[Hostile]:
    paths = [p for p, _ in field_paths(wire)]
    arrays = [(*p, "data") for p, v in field_paths(wire) if is_array(v)]
    where = st.one_of(st.just(()), st.sampled_from(paths), *([st.sampled_from(arrays)] if arrays else []))
    # more than the whole payload: the unpacker runs out of bytes whatever follows the header
    length = st.one_of(st.sampled_from([2**32 - 1, 2**31]), st.integers(len(encoded) + 64, 2**32 - 1))

    def build(t: tuple[str, int, bytes, FieldPath]) -> Hostile:
        name, declared, tail, path = t
        raw = HUGE_HEADERS[name] + struct.pack(">I", declared) + (b"\x01" if name == "ext32" else b"") + tail
        payload = pack_with(wire, path, raw) if path else raw
        return Hostile("huge_length", f"{name} of {declared} at {pathname(path) or 'top'}", payload)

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
        lambda v: Hostile("schema_version", f"schema_version {v!r}", pack({**wire, "schema_version": v}))
    )
    missing = st.just(Hostile("schema_version", "no schema_version", pack(removed(wire, ("schema_version",)))))
    return st.one_of(changed, missing)


def _kind(model: type[Message], wire: dict[str, Any]) -> SearchStrategy[Hostile]:
    others = sorted({m.KIND for m in _models()} - {model.KIND})
    kinds = st.one_of(
        st.sampled_from(others),
        st.text(max_size=24).filter(lambda k: k != model.KIND),
        st.sampled_from([None, 0, model.KIND.encode(), model.KIND.upper(), [model.KIND]]),
    )
    changed = kinds.map(lambda k: Hostile("kind", f"kind {k!r}", pack({**wire, "kind": k})))
    missing = st.just(Hostile("kind", "no kind", pack(removed(wire, ("kind",)))))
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
    arrays = [(p, v) for p, v in field_paths(wire) if is_array(v)]

    def one(path: FieldPath, array: dict[str, Any]) -> SearchStrategy[Hostile]:
        dtype = np.dtype(array["dtype"])
        shape, data = list(array["shape"]), array["data"]
        count = math.prod(shape)
        name = pathname(path)

        def made(detail: str, **fields: Any) -> Hostile:
            return Hostile("array", f"{name}: {detail}", pack(replaced(wire, path, {**array, **fields})))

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
                lambda k: Hostile("array", f"{name}: no {k}", pack(removed(wire, (*path, k))))
            ),
            st.just(Hostile("array", f"{name}: extra key", pack(replaced(wire, path, {**array, "order": "C"})))),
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
    return [(p, v) for p, v in field_paths(wire) if is_array(v) and np.dtype(v["dtype"]).kind == "f" and v["data"]]


def _float_fields(wire: dict[str, Any]) -> list[FieldPath]:
    return [p for p, v in field_paths(wire) if isinstance(v, float)]


def _non_finite(wire: dict[str, Any], tensors: list[FieldPath]) -> SearchStrategy[Hostile]:
    options: list[SearchStrategy[Hostile]] = []
    fields = _float_fields(wire)
    if fields:
        options.append(
            st.tuples(st.sampled_from(fields), st.sampled_from(NON_FINITE)).map(
                lambda t: Hostile("non_finite", f"{pathname(t[0])} = {t[1]}", pack(replaced(wire, t[0], t[1])))
            )
        )
    arrays = _float_arrays(wire)
    if arrays:

        def poisoned(t: tuple[tuple[FieldPath, dict[str, Any]], int, float]) -> Hostile:
            (path, array), index, value = t
            values = np.frombuffer(array["data"], dtype=np.dtype(array["dtype"])).copy()
            values[index % values.size] = value
            detail = f"{pathname(path)}[{index % values.size}] = {value}"
            return Hostile("non_finite", detail, pack(replaced(wire, path, {**array, "data": values.tobytes()})))

        options.append(
            st.tuples(st.sampled_from(arrays), st.integers(0, 2**31), st.sampled_from(NON_FINITE)).map(poisoned)
        )
    for path in tensors:

        def poison(t: tuple[int, float], path: FieldPath = path) -> Hostile:
            return poisoned_tensors(wire, path, *t)

        options.append(st.tuples(st.integers(0, 2**31), st.sampled_from(NON_FINITE)).map(poison))
    return st.one_of(options)


# ---------------------------------------------------------------------------- actor ids


SAFE_ID = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789-_.", min_size=1, max_size=16)


def _actor_id(wire: dict[str, Any], key: str) -> SearchStrategy[Hostile]:
    ours = actor_id_of(key)
    ids = st.one_of(SAFE_ID, st.text(max_size=24), st.sampled_from(["", "*", "**", f"{ours}/x", ours.upper() + "x"]))
    return ids.filter(lambda a: a != ours).map(
        lambda a: Hostile("actor_id", f"actor_id {a!r} on {key}", pack({**wire, "actor_id": a}))
    )


# ---------------------------------------------------------------------------- the strategy


def applicable(valid: Message, key: str | None = None) -> tuple[str, ...]:
    """The families that can break ``valid`` (on ``key``)."""
    wire = wire_form(valid)
    found = {"random_bytes", "not_a_map", "wrong_field", "missing_field", "extra_field", "truncated"}
    found |= {"deep_nesting", "huge_length", "schema_version", "kind"}
    if type(valid).max_bytes() <= OVERSIZE_MAX_CAP:
        found.add("oversize")
    if any(is_array(v) for _, v in field_paths(wire)):
        found.add("array")
    tensors = tensor_fields(wire)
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
    tensors = tensor_fields(wire)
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
        "tensors": lambda: tensor_family(wire, tensors),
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

    with global_rng.LOCK:  # Hypothesis seeds NumPy's global generator: not while a Meta-World env draws its goals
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
