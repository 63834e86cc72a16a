"""The one codec: pydantic message <-> msgpack bytes (docs/design.md, decision 2).

Decoding order: cap the payload size, unpack msgpack (no extension types, nothing executable),
check the message kind and schema version, then validate with pydantic.
"""

from __future__ import annotations

import logging
import reprlib
from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from modec.errors import (
    InvalidMessage,
    MalformedPayload,
    PayloadTooLarge,
    SchemaVersionMismatch,
    WireError,
)
from modec.wire.models import Message

M = TypeVar("M", bound=Message)
log = logging.getLogger(__name__)
_brief = reprlib.Repr()
_brief.maxlevel, _brief.maxstring, _brief.maxother = 2, 40, 40


def brief(value: Any) -> str:
    """A short repr of a value from the wire: a plain repr of a map nested a thousand deep
    raises RecursionError (and a long one floods the log)."""
    return _brief.repr(value)


def encode(message: Message) -> bytes:
    """Serialise a message to msgpack bytes."""
    return msgpack.packb(message.model_dump(mode="python"), use_bin_type=True)


def decode(payload: bytes | bytearray, model: type[M], max_bytes: int | None = None) -> M:
    """Decode ``payload`` as ``model``; raise a WireError subclass naming the problem."""
    cap = model.max_bytes() if max_bytes is None else max_bytes
    if len(payload) > cap:
        raise PayloadTooLarge(f"{model.KIND} payload of {len(payload)} bytes exceeds the cap of {cap}")
    try:
        raw = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True, use_list=True)
    except (msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise MalformedPayload(f"{model.KIND}: not valid msgpack ({exc})") from exc
    if not isinstance(raw, dict):
        raise MalformedPayload(f"{model.KIND}: top level must be a map, got {type(raw).__name__}")
    kind = raw.get("kind")
    if kind != model.KIND:
        raise InvalidMessage(f"expected a {model.KIND!r} message, got kind {brief(kind)}")
    version = raw.get("schema_version")
    if version != model.SCHEMA_VERSION:
        raise SchemaVersionMismatch(
            f"{model.KIND} schema version {brief(version)}; this build speaks {model.SCHEMA_VERSION}"
        )
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InvalidMessage(f"{model.KIND}: field {where}: {first['msg']}") from exc
    except (TypeError, OverflowError, ArithmeticError, MemoryError) as exc:  # raised past pydantic
        raise InvalidMessage(f"{model.KIND}: {type(exc).__name__}: {exc}") from exc


def decode_or_none(payload: bytes | bytearray, model: type[M], where: str) -> M | None:
    """``decode``, or log why the message is dropped and return None (the caller counts it)."""
    try:
        return decode(payload, model)
    except WireError as exc:
        log.warning("dropped a %s message on %s: %s", model.KIND, where, exc)
        return None
