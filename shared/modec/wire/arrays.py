"""numpy arrays on the wire: dtype + shape + raw bytes, never pickles."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import PlainSerializer, PlainValidator, WithJsonSchema

# Only plain numeric and bool dtypes travel; object / void / string dtypes are refused.
ALLOWED_DTYPES = frozenset(
    [
        "bool",
        "uint8",
        "int8",
        "uint16",
        "int16",
        "uint32",
        "int32",
        "int64",
        "uint64",
        "float16",
        "float32",
        "float64",
    ]
)


def pack_array(array: np.ndarray) -> dict[str, Any]:
    """The wire form of an array (a dict msgpack can pack)."""
    array = np.ascontiguousarray(array)
    if array.dtype.name not in ALLOWED_DTYPES:
        raise ValueError(f"dtype {array.dtype.name} cannot travel; use one of {sorted(ALLOWED_DTYPES)}")
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def unpack_array(value: Any) -> np.ndarray:
    """Rebuild an array from its wire form, checking dtype, shape and byte count."""
    if isinstance(value, np.ndarray):
        return value
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise ValueError("an array must be a map with exactly 'dtype', 'shape' and 'data'")
    if not isinstance(value["dtype"], str):
        raise ValueError("an array's dtype must be a string such as '<f4'")
    try:
        dtype = np.dtype(value["dtype"])
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"unknown dtype {value['dtype']!r}") from exc
    if dtype.name not in ALLOWED_DTYPES:
        raise ValueError(f"dtype {dtype.name} is not allowed on the wire")
    shape = value["shape"]
    if not isinstance(shape, list) or len(shape) > 8 or not all(type(d) is int and 0 <= d < 2**31 for d in shape):
        raise ValueError("shape must be a list of at most 8 integers in [0, 2**31)")
    data = value["data"]
    if not isinstance(data, bytes):
        raise ValueError("array data must be bytes")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) != expected:
        raise ValueError(f"array data has {len(data)} bytes, shape {shape} of {dtype.name} needs {expected}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


Array = Annotated[
    np.ndarray,
    PlainValidator(unpack_array),
    PlainSerializer(pack_array, when_used="always"),
    WithJsonSchema({"type": "object", "description": "dtype + shape + bytes"}),
]
"""A pydantic field type for numpy arrays that (de)serialises to the wire form."""
