"""Binary codec for :mod:`dlfo.wire.messages`: a validated JSON header plus raw array buffers.

Wire layout of one payload (all integers little-endian)::

    0   4 bytes  magic b"DLFO"
    4   u16      codec format version (2)
    6   u16      reserved, 0
    8   u32      header length H
    12  H bytes  header, UTF-8 JSON:
                 {"t": type name, "v": schema version, "f": scalar fields,
                  "a": [[name, dtype, shape, offset, nbytes], ...]}
    ... zero padding to the next 8-byte boundary D (the data start), then each array's
        raw bytes at D + offset (offsets 8-byte aligned).

Offsets count from the data start, so the array table depends only on the arrays' dtypes
and shapes and is computed once per layout. Format 1 (offsets from the start of the
payload) is still read, so older recordings replay.

The header is written and parsed with orjson. JSON has no NaN: a non-finite float in a
scalar field is written as ``null`` (pydantic's JSON convention), which the receiver then
refuses by field name unless the field is optional.

Decoding views the arrays with ``numpy.frombuffer`` (no copy; the arrays are read-only)
and validates every field with the message's pydantic model, so a NaN where NaN is not
allowed, a wrong shape or a missing field is refused. Every failure raises
:class:`DecodeError` with a message that names the problem.

The Zenoh encoding of a sample names the type and schema version:
``application/vnd.dlfo;<Type>@<version>`` (see :func:`encoding_for`).
"""

from __future__ import annotations

import functools
import math
import struct
from typing import Any, TypeVar

import numpy as np
import orjson
from pydantic import ValidationError

from dlfo.wire.arrays import array_specs
from dlfo.wire.messages import MESSAGE_TYPES, Message

MAGIC = b"DLFO"
FORMAT_VERSION = 2
#: Formats this build reads: 1 had absolute array offsets, 2 has offsets from the data start.
READ_FORMATS = (1, 2)
MIME = "application/vnd.dlfo"
_PREFIX = struct.Struct("<4sHHI")  # magic, format, reserved, header length
_ALIGN = 8
_HEADER_KEYS = frozenset("tvfa")
#: Refuse headers larger than this (a corrupted length field must not allocate gigabytes).
MAX_HEADER_BYTES = 1 << 20

M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    """A payload that is not a valid dlfo message; the text says what is wrong."""


def encoding_for(cls: type[Message]) -> str:
    """The Zenoh encoding string for a message type, e.g. ``application/vnd.dlfo;Scan@1``."""
    return f"{MIME};{cls.type_name()}@{cls.schema_version}"


def parse_encoding(encoding: str) -> tuple[str, int]:
    """``"application/vnd.dlfo;Scan@1"`` -> ``("Scan", 1)``; raises :class:`DecodeError`."""
    mime, _, schema = str(encoding).partition(";")
    if mime != MIME or "@" not in schema:
        raise DecodeError(f"encoding {encoding!r} is not a dlfo message encoding")
    name, _, version = schema.partition("@")
    try:
        return name, int(version)
    except ValueError:
        raise DecodeError(f"encoding {encoding!r} has a non-integer schema version") from None


def _pad(n: int) -> int:
    return (-n) % _ALIGN


#: Types a scalar field may hold to be written to the header as is (anything else, such as
#: a nested message or a dict, goes through pydantic's JSON serialisation).
_PLAIN = (int, float, str, bool, type(None))


def _scalar_fields(msg: Message, specs: dict) -> dict[str, Any]:
    names = _scalar_names(type(msg))
    values = {name: getattr(msg, name) for name in names}
    for value in values.values():
        # anything but a plain finite scalar: pydantic's JSON form (NaN/inf become null)
        if type(value) not in _PLAIN or (type(value) is float and not math.isfinite(value)):
            return msg.model_dump(mode="json", exclude=set(specs))
    return values


@functools.cache
def _scalar_names(cls: type[Message]) -> tuple[str, ...]:
    specs = array_specs(cls)
    return tuple(name for name in cls.model_fields if name not in specs)


@functools.lru_cache(maxsize=1024)
def _layout(names: tuple[str, ...], arrays: tuple[tuple[np.dtype, tuple[int, ...]], ...]) -> tuple:
    """Array table rows ``(name, dtype, shape, offset, nbytes)`` and the zero padding after
    each array, for arrays of these dtypes and shapes."""
    rows, pads, offset = [], [], 0
    for name, (dtype, shape) in zip(names, arrays, strict=True):
        nbytes = math.prod(shape) * dtype.itemsize
        rows.append((name, dtype.str, shape, offset, nbytes))
        pads.append(bytes(_pad(nbytes)))
        offset += nbytes + len(pads[-1])
    return tuple(rows), tuple(pads)


def _dumps(header: dict[str, Any]) -> bytes:
    try:
        return orjson.dumps(header)
    except TypeError as exc:
        raise ValueError(f"cannot encode {header['t']} header: {exc}") from None


def encode(msg: Message) -> bytes:
    """Serialise a message to one ``bytes`` payload (one copy of each array)."""
    cls = type(msg)
    specs = array_specs(cls)
    header = {"t": cls.type_name(), "v": cls.schema_version, "f": _scalar_fields(msg, specs), "a": ()}
    if not specs:  # no arrays: nothing to lay out
        hbytes = _dumps(header)
        return _PREFIX.pack(MAGIC, FORMAT_VERSION, 0, len(hbytes)) + hbytes
    arrays = [getattr(msg, name) for name in specs]
    table, pads = _layout(tuple(specs), tuple((a.dtype, a.shape) for a in arrays))
    header["a"] = table
    hbytes = _dumps(header)
    head = _PREFIX.pack(MAGIC, FORMAT_VERSION, 0, len(hbytes)) + hbytes
    parts: list[Any] = [head, bytes(_pad(len(head)))]
    for arr, pad in zip(arrays, pads, strict=True):
        parts.append(arr)
        parts.append(pad)
    try:
        return b"".join(parts)  # numpy arrays are buffers: one copy, straight into the payload
    except TypeError:  # a non-contiguous array (a slice, a transpose) has to be packed first
        return b"".join(np.ascontiguousarray(p) if isinstance(p, np.ndarray) else p for p in parts)


def peek_type(payload: bytes | memoryview) -> str:
    """The message type name stored in a payload's header, without validating it."""
    return _read_header(memoryview(payload))[0]["t"]


def _read_header(buf: bytes | memoryview) -> tuple[dict[str, Any], int, int]:
    if len(buf) < _PREFIX.size:
        raise DecodeError(f"payload of {len(buf)} bytes is shorter than the {_PREFIX.size}-byte prefix")
    magic, fmt, _, hlen = _PREFIX.unpack_from(buf, 0)
    if magic != MAGIC:
        raise DecodeError(f"bad magic {bytes(magic)!r}: not a dlfo payload")
    if fmt not in READ_FORMATS:
        raise DecodeError(f"codec format {fmt} is not supported (this build reads {READ_FORMATS})")
    if hlen > MAX_HEADER_BYTES or _PREFIX.size + hlen > len(buf):
        raise DecodeError(f"header length {hlen} exceeds the payload ({len(buf)} bytes): truncated")
    try:
        header = orjson.loads(buf[_PREFIX.size : _PREFIX.size + hlen])
    except orjson.JSONDecodeError as exc:
        raise DecodeError(f"header is not valid JSON: {exc}") from None
    if type(header) is not dict or not header.keys() >= _HEADER_KEYS:
        raise DecodeError("header lacks one of the keys t, v, f, a")
    return header, _PREFIX.size + hlen, fmt


def decode(payload: bytes | memoryview, expected: type[M] | None = None) -> M:
    """Parse and validate a payload.

    Args:
        payload: the bytes of one sample.
        expected: the message class the caller wants; a payload of another type is refused.

    Raises:
        DecodeError: truncated, garbage, wrong type or version, inconsistent shapes, or a
            field that fails validation (NaN where not allowed, out-of-range values).
    """
    buf = payload if type(payload) is bytes else memoryview(payload)  # bytes: no buffer export per array
    header, header_end, fmt = _read_header(buf)
    base = header_end + _pad(header_end) if fmt >= 2 else 0  # what array offsets count from
    name, version = header["t"], header["v"]
    cls = MESSAGE_TYPES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise DecodeError(f"unknown message type {name!r}")
    if expected is not None and cls is not expected:
        raise DecodeError(f"expected a {expected.type_name()} message, got {name}")
    if version != cls.schema_version:
        raise DecodeError(f"{name} schema version {version} != supported {cls.schema_version}")
    values = header["f"]
    if not isinstance(values, dict):
        raise DecodeError("header field 'f' is not an object")
    specs = array_specs(cls)
    table = header["a"]
    if not isinstance(table, list) or len(table) != len(specs):
        raise DecodeError(f"{name} carries {len(specs)} arrays, header lists {table!r:.80}")
    for row in table:
        _view_array(cls, specs, row, buf, base, header_end, values)
    try:
        return cls.__pydantic_validator__.validate_python(values)  # type: ignore[return-value]
    except ValidationError as exc:
        raise DecodeError(f"invalid {name}: {summarise(exc)}") from None


def _view_array(
    cls: type[Message], specs: dict, row: Any, buf: bytes | memoryview, base: int, header_end: int, out: dict
) -> None:
    """Check one array table entry against the payload and put its zero-copy view in ``out``.

    The array's bytes start at ``base + offset`` and must lie after the header. Dtypes are
    compared as the encoder writes them (``numpy.dtype.str``)."""
    try:
        aname, dtype_str, shape, offset, nbytes = row
        spec = specs[aname]
    except (KeyError, TypeError, ValueError) as exc:
        raise DecodeError(f"{cls.type_name()}: malformed array entry {row!r:.80} ({exc})") from None
    if dtype_str != spec.dtype:
        raise DecodeError(f"{cls.type_name()}.{aname}: dtype {dtype_str!r}, expected {spec.dtype}")
    count = 1
    for dim in shape if type(shape) is list else ():
        if type(dim) is not int or dim < 0:
            count = -1
            break
        count *= dim
    dtype = spec.np_dtype
    if type(shape) is not list or count < 0 or count * dtype.itemsize != nbytes:
        raise DecodeError(f"{cls.type_name()}.{aname}: shape {shape!r:.40} does not match {nbytes!r:.20} bytes")
    start = base + offset if type(offset) is int else -1
    if start < header_end or start + nbytes > len(buf):
        raise DecodeError(
            f"{cls.type_name()}.{aname}: bytes [{base}+{offset}, +{nbytes}) lie outside the "
            f"payload of {len(buf)} bytes: truncated"
        )
    if nbytes:
        out[aname] = np.frombuffer(buf, dtype, count, start).reshape(shape)
    else:
        out[aname] = _empty(dtype, tuple(shape))


@functools.lru_cache(maxsize=256)
def _empty(dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """A shared, read-only array without elements (absent optional arrays are common)."""
    arr = np.zeros(shape, dtype)
    arr.flags.writeable = False
    return arr


def summarise(exc: ValidationError) -> str:
    """A model's validation errors in one line: ``field: problem`` for the first four."""
    parts = []
    for err in exc.errors()[:4]:
        loc = ".".join(str(p) for p in err["loc"]) or "<root>"
        parts.append(f"{loc}: {str(err['msg']).removeprefix('Value error, ')}")
    return "; ".join(parts)


def roundtrip_equal(a: Message, b: Message) -> bool:
    """Field-by-field equality that compares arrays by value, for tests and replay checks."""
    if type(a) is not type(b):
        return False
    for name in type(a).model_fields:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if not (x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)):
                return False
        elif isinstance(x, Message):
            if not roundtrip_equal(x, y):
                return False
        elif x != y:
            return False
    return True
