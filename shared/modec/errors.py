"""The project's error hierarchy: every error modec raises on purpose is one of these."""

from __future__ import annotations


class ModecError(Exception):
    """Base of every error raised on purpose by modec."""


class ConfigError(ModecError):
    """A setting is wrong; the message names the setting and what to change."""


class WireError(ModecError):
    """A message from the network could not be accepted (it is counted and dropped)."""


class PayloadTooLarge(WireError):
    """The payload is larger than the cap for its message type; it was not decoded."""


class MalformedPayload(WireError):
    """The payload is not valid msgpack or does not have the structure of a message."""


class SchemaVersionMismatch(WireError):
    """The message carries a schema version this build does not speak."""


class InvalidMessage(WireError):
    """The payload decoded but failed validation (bad field, NaN where forbidden, ...)."""


class TransportError(ModecError):
    """The transport could not be opened or a peer could not be reached in time."""
