"""The wire form of a message as the fuzzer breaks it: the map ``encode`` packs, paths into it, and
msgpack written by hand where a value must be raw bytes (:mod:`modec.wire.fuzz`)."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import msgpack

from modec.wire.models import Message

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


def field_paths(tree: dict[str, Any], prefix: FieldPath = ()) -> list[tuple[FieldPath, Any]]:
    """Every (path, value) below ``tree``; an array's wire map is a leaf."""
    out: list[tuple[FieldPath, Any]] = []
    for name, value in tree.items():
        path = (*prefix, name)
        out.append((path, value))
        if isinstance(value, dict) and set(value) != ARRAY_KEYS:
            out.extend(field_paths(value, path))
    return out


def is_array(value: Any) -> bool:
    return isinstance(value, dict) and set(value) == ARRAY_KEYS


def replaced(tree: dict[str, Any], path: FieldPath, value: Any) -> dict[str, Any]:
    """A copy of ``tree`` with the value at ``path`` replaced (the rest shared, not copied)."""
    head, *rest = path
    return {**tree, head: replaced(tree[head], tuple(rest), value) if rest else value}


def removed(tree: dict[str, Any], path: FieldPath) -> dict[str, Any]:
    head, *rest = path
    if not rest:
        return {k: v for k, v in tree.items() if k != head}
    return {**tree, head: removed(tree[head], tuple(rest))}


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def map_header(n: int) -> bytes:
    return (
        bytes([0x80 | n])
        if n < 16
        else (b"\xde" + struct.pack(">H", n) if n < 1 << 16 else b"\xdf" + struct.pack(">I", n))
    )


def pack_with(tree: dict[str, Any], path: FieldPath, raw: bytes) -> bytes:
    """``tree`` packed as msgpack with the bytes ``raw`` standing for the value at ``path``."""
    head, *rest = path
    items = [*tree.items(), *([(head, None)] if head not in tree else [])]
    parts = [map_header(len(items))]
    for name, value in items:
        parts.append(pack(name))
        if name == head:
            parts.append(pack_with(value if isinstance(value, dict) else {}, tuple(rest), raw) if rest else raw)
        else:
            parts.append(pack(value))
    return b"".join(parts)


def pathname(path: FieldPath) -> str:
    return ".".join(path)
