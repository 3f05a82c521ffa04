"""Typed numpy array fields for pydantic message models.

A message field declared as ``Array(dtype="<f4", shape=(None, 3))`` holds a numpy array of
exactly that little-endian dtype and shape (``None`` is a free dimension). Validation
converts lists and other dtypes when the conversion is exact-kind (floats to floats, ints to
ints), checks the shape, and by default refuses NaN and infinity. Arrays already of the
right dtype are not copied, so the codec's zero-copy ``numpy.frombuffer`` views survive.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from pydantic import PlainSerializer, PlainValidator, WithJsonSchema


@dataclass(frozen=True)
class ArraySpec:
    """Dtype, shape and finiteness contract of one array field.

    Attributes:
        dtype: numpy dtype string, little-endian (``"<f4"``, ``"<f8"``, ``"<i4"``, ``"|u1"``).
        shape: expected shape; ``None`` entries are free.
        allow_nonfinite: whether NaN/inf values are allowed (float dtypes only).
    """

    dtype: str
    shape: tuple[int | None, ...]
    allow_nonfinite: bool = False
    #: ``numpy.dtype(dtype)``, built once (validation runs on every received message).
    np_dtype: np.dtype = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "np_dtype", np.dtype(self.dtype))

    def check(self, value: Any) -> np.ndarray:
        """Return ``value`` as an array meeting this spec, or raise ``ValueError``."""
        want = self.np_dtype
        if type(value) is np.ndarray and value.dtype == want:
            arr = value  # the decoder's zero-copy views take this path: nothing to convert
        else:
            if isinstance(value, dict):
                value = _array_from_jsonable(value)
            if isinstance(value, (bytes, bytearray, memoryview)) and want == np.uint8:
                arr = np.frombuffer(value, dtype=np.uint8)
            else:
                arr = np.asarray(value)
            if arr.dtype != want:
                if arr.size and arr.dtype.kind not in _COMPATIBLE_KINDS[want.kind]:
                    raise ValueError(f"dtype {arr.dtype} cannot hold {self.dtype} data")
                arr = arr.astype(want)
        if arr.size == 0 and arr.ndim != len(self.shape):
            arr = arr.reshape(tuple(0 if d is None else d for d in self.shape))
        shape = arr.shape
        if len(shape) != len(self.shape):
            raise ValueError(f"expected {len(self.shape)} dimensions {self.shape_str}, got {shape}")
        for axis, (expect, got) in enumerate(zip(self.shape, shape, strict=True)):
            if expect is not None and expect != got:
                raise ValueError(f"axis {axis} must have length {expect} {self.shape_str}, got {shape}")
        if not self.allow_nonfinite and want.kind == "f" and arr.size and not _all_finite(arr):
            raise ValueError("contains NaN or infinity")
        return arr

    @property
    def shape_str(self) -> str:
        return "(" + ", ".join("N" if d is None else str(d) for d in self.shape) + ")"


#: Up to this many elements a Python loop checks finiteness faster than numpy's ufunc
#: machinery, whose first call after a large copy costs ~20 us (cold caches).
_SMALL = 64


def _all_finite(arr: np.ndarray) -> bool:
    if arr.size <= _SMALL:
        return all(map(math.isfinite, arr.ravel().tolist()))
    return bool(np.isfinite(arr).all())


_COMPATIBLE_KINDS = {"f": "fiub", "i": "iub", "u": "ub", "b": "b"}


def Array(dtype: str, shape: tuple[int | None, ...], allow_nonfinite: bool = False) -> Any:
    """An ``Annotated`` numpy array type for a pydantic field (see module docstring)."""
    spec = ArraySpec(dtype=dtype, shape=shape, allow_nonfinite=allow_nonfinite)
    schema = {
        "type": "object",
        "description": f"numpy array, dtype {dtype}, shape {spec.shape_str}",
        "properties": {
            "dtype": {"type": "string", "const": dtype},
            "shape": {"type": "array", "items": {"type": "integer"}},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    }
    return Annotated[
        np.ndarray,
        spec,
        PlainValidator(spec.check),
        PlainSerializer(_array_to_jsonable, when_used="json"),
        WithJsonSchema(schema),
    ]


def _array_to_jsonable(arr: np.ndarray) -> dict[str, Any]:
    import base64

    return {
        "dtype": arr.dtype.str,
        "shape": list(arr.shape),
        "data": base64.b64encode(np.ascontiguousarray(arr).tobytes()).decode("ascii"),
    }


def _array_from_jsonable(obj: dict[str, Any]) -> np.ndarray:
    """Inverse of the JSON form: ``{"dtype", "shape", "data" (base64)}``."""
    import base64
    import binascii

    try:
        raw = base64.b64decode(obj["data"], validate=True)
        arr = np.frombuffer(raw, dtype=np.dtype(obj["dtype"]))
        return arr.reshape([int(d) for d in obj["shape"]])
    except (KeyError, TypeError, ValueError, binascii.Error) as exc:
        raise ValueError(f"malformed array object: {exc}") from exc


@functools.cache
def array_specs(model_cls: type) -> dict[str, ArraySpec]:
    """The array fields of a pydantic model class, by field name, in declaration order.

    Cached per class (the codec asks on every message); do not mutate the result."""
    specs: dict[str, ArraySpec] = {}
    for name, info in model_cls.model_fields.items():
        for meta in info.metadata:
            if isinstance(meta, ArraySpec):
                specs[name] = meta
    return specs
