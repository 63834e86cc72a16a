"""Hostile safetensors payloads: weights that do not parse, or parse for another network, or hold NaN
(the ``tensors`` and ``non_finite`` families of :mod:`modec.wire.fuzz`)."""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np
from hypothesis import strategies as st
from hypothesis.strategies import SearchStrategy

from modec.wire.fuzz_form import (
    FieldPath,
    Hostile,
    pack,
    pathname,
    replaced,
)


def safetensors(data: Any) -> tuple[dict[str, Any], bytes] | None:
    """(header, tensor bytes) of safetensors ``data``, or None if it is not safetensors."""
    if not isinstance(data, bytes) or len(data) < 8:
        return None
    (n,) = struct.unpack("<Q", data[:8])
    try:
        header = json.loads(data[8 : 8 + n])
    except (ValueError, UnicodeDecodeError):
        return None
    return (header, data[8 + n :]) if isinstance(header, dict) else None


def safetensors_bytes(header: dict[str, Any], body: bytes) -> bytes:
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw + body


SAFETENSORS_FLOATS = {"F16": np.float16, "F32": np.float32, "F64": np.float64}


def poisoned_tensors(wire: dict[str, Any], path: FieldPath, index: int, value: float) -> Hostile:
    parsed = safetensors(wire[path[0]])
    assert parsed is not None, f"{path} is not one of tensor_fields(wire)"
    header, body = parsed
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
    detail = f"{pathname(path)}: {name}[{index % values.size}] = {value}"
    return Hostile("non_finite", detail, pack(replaced(wire, path, safetensors_bytes(header, poisoned))))


def tensor_fields(wire: dict[str, Any]) -> list[FieldPath]:
    """Top-level bytes fields that hold safetensors with at least one non-empty float tensor."""
    found: list[FieldPath] = []
    for name, value in wire.items():
        parsed = safetensors(value)
        if parsed is not None and any(
            k != "__metadata__" and e.get("dtype") in SAFETENSORS_FLOATS and e["data_offsets"][1] > e["data_offsets"][0]
            for k, e in parsed[0].items()
        ):
            found.append((name,))
    return found


def tensor_family(wire: dict[str, Any], paths: list[FieldPath]) -> SearchStrategy[Hostile]:
    """Safetensors that do not load (detail "invalid") or load but fit another network ("mismatch")."""

    def one(path: FieldPath) -> SearchStrategy[Hostile]:
        data = wire[path[0]]
        parsed = safetensors(data)
        assert parsed is not None, f"{path} is not one of tensor_fields(wire)"
        header, body = parsed
        names = sorted(k for k in header if k != "__metadata__")
        name = pathname(path)

        def made(detail: str, tensors: bytes) -> Hostile:
            return Hostile("tensors", f"{name}: {detail}", pack(replaced(wire, path, tensors)))

        return st.one_of(
            st.binary(min_size=8, max_size=256).map(lambda b: made("invalid: random bytes", b)),
            st.integers(8, len(data) - 1).map(lambda n: made(f"invalid: cut to {n} bytes", data[:n])),
            st.sampled_from([2**63, 2**32, len(data)]).map(
                lambda n: made(f"invalid: header length {n}", struct.pack("<Q", n) + data[8:])
            ),
            st.just(made("invalid: header not JSON", struct.pack("<Q", 8) + b"{{{{{{{{" + body)),
            st.sampled_from(names).map(
                lambda k: made(
                    f"mismatch: no {k}", safetensors_bytes(without(header, k, body), dropped(header, k, body))
                )
            ),
            st.tuples(st.sampled_from(names), st.text(min_size=1, max_size=12).filter(lambda n: n not in header)).map(
                lambda t: made(f"mismatch: {t[0]} renamed {t[1]!r}", safetensors_bytes(renamed(header, *t), body))
            ),
        )

    return st.sampled_from(paths).flatmap(one)


def renamed(header: dict[str, Any], old: str, new: str) -> dict[str, Any]:
    return {(new if k == old else k): v for k, v in header.items()}


def without(header: dict[str, Any], name: str, body: bytes) -> dict[str, Any]:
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


def dropped(header: dict[str, Any], name: str, body: bytes) -> bytes:
    start, end = header[name]["data_offsets"]
    return body[:start] + body[end:]
