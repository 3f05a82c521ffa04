"""Decode ROS 2 ``sensor_msgs/msg/PointCloud2`` messages into numpy arrays.

Input is a *decoded* message object, e.g. as yielded by ``mcap.reader.make_reader(...,
decoder_factories=[mcap_ros2.decoder.DecoderFactory()]).iter_decoded_messages()`` or an
``rclpy`` message: anything with the attributes ``height``, ``width``, ``fields`` (each with
``name``, ``offset``, ``datatype``, ``count``), ``is_bigendian``, ``point_step``,
``row_step``, ``data`` and ``is_dense`` (``header`` is optional).

Layout rules honoured (REP/``sensor_msgs`` semantics):
- a point is ``point_step`` bytes; each field starts at ``offset`` within it, holds ``count``
  elements of ``datatype`` (1 INT8, 2 UINT8, 3 INT16, 4 UINT16, 5 INT32, 6 UINT32,
  7 FLOAT32, 8 FLOAT64) in the byte order given by ``is_bigendian``; bytes not covered by a
  field are padding;
- a row is ``width`` points followed by padding up to ``row_step`` bytes; an organised cloud
  has ``height > 1`` rows (e.g. one per laser ring), an unorganised one ``height == 1``;
- invalid returns are NaN points (``is_dense == False``); they are kept, in order, so the
  result can be reshaped to ``(height, width, 3)``. :func:`dlfo.registration.filtering.
  drop_nonfinite` removes them.

Any inconsistency raises :class:`PointCloud2Error` naming the problem.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dlfo.registration.errors import PointCloud2Error

#: ``sensor_msgs/PointField`` datatype constants -> numpy kind/size (byte order added later).
POINTFIELD_DTYPES: dict[int, str] = {
    1: "i1",
    2: "u1",
    3: "i2",
    4: "u2",
    5: "i4",
    6: "u4",
    7: "f4",
    8: "f8",
}
#: Fields that make up the point coordinates.
XYZ_FIELDS = ("x", "y", "z")
_REQUIRED_ATTRS = ("height", "width", "fields", "is_bigendian", "point_step", "row_step", "data")


@dataclass(frozen=True)
class FieldSpec:
    """One ``PointField``: name, byte offset in the point, datatype constant, element count."""

    name: str
    offset: int
    datatype: int
    count: int

    @property
    def size(self) -> int:
        """Bytes occupied by the field (element size x count)."""
        return np.dtype(POINTFIELD_DTYPES[self.datatype]).itemsize * self.count


@dataclass(frozen=True)
class DecodedCloud:
    """A decoded ``PointCloud2``.

    Attributes:
        xyz: (height * width, 3) coordinates [m] in the message's frame, row-major, NaN kept.
        fields: requested extra fields, name -> (N,) array, or (N, count) for count > 1, in
            native byte order and the field's own dtype (e.g. float32 intensity, uint16 ring).
        height / width: organisation of the cloud (``height == 1``: unorganised).
        is_dense: the message's claim that no point is invalid.
        frame_id: ``header.frame_id`` ('' when absent).
        stamp_ns: ``header.stamp`` in nanoseconds (0 when absent).
    """

    xyz: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    height: int = 1
    width: int = 0
    is_dense: bool = False
    frame_id: str = ""
    stamp_ns: int = 0

    @property
    def finite_mask(self) -> np.ndarray:
        """(N,) bool, rows whose three coordinates are finite."""
        return np.isfinite(self.xyz).all(axis=1)


def _uint(msg: Any, name: str) -> int:
    value = getattr(msg, name)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise PointCloud2Error(f"PointCloud2.{name} must be a non-negative integer, got {value!r}")
    return int(value)


def _field_specs(msg: Any, point_step: int) -> dict[str, FieldSpec]:
    """Validate ``msg.fields``; name -> spec."""
    specs: dict[str, FieldSpec] = {}
    for i, f in enumerate(msg.fields):
        try:
            spec = FieldSpec(str(f.name), int(f.offset), int(f.datatype), int(f.count))
        except (AttributeError, TypeError, ValueError) as exc:
            raise PointCloud2Error(f"PointCloud2.fields[{i}] is not a PointField: {exc}") from exc
        if spec.name in specs:
            raise PointCloud2Error(f"PointCloud2 field '{spec.name}' appears twice")
        if spec.datatype not in POINTFIELD_DTYPES:
            raise PointCloud2Error(
                f"PointCloud2 field '{spec.name}' has unknown datatype {spec.datatype} (valid 1-8)"
            )
        if spec.offset < 0 or spec.count < 1:
            raise PointCloud2Error(
                f"PointCloud2 field '{spec.name}' has offset {spec.offset}, count {spec.count}"
            )
        if spec.offset + spec.size > point_step:
            raise PointCloud2Error(
                f"PointCloud2 field '{spec.name}' (offset {spec.offset}, {spec.size} bytes) "
                f"overruns point_step {point_step}"
            )
        specs[spec.name] = spec
    return specs


def _data_bytes(data: Any) -> np.ndarray:
    """``msg.data`` (bytes, bytearray, memoryview, array, list of ints) -> (B,) uint8 view."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8)
    if isinstance(data, (list, tuple)):
        try:
            return np.frombuffer(bytes(data), dtype=np.uint8)
        except (TypeError, ValueError) as exc:
            raise PointCloud2Error(f"PointCloud2.data is not a byte sequence: {exc}") from exc
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError as exc:
        raise PointCloud2Error(
            f"PointCloud2.data is not a byte buffer ({type(data).__name__})"
        ) from exc


def _rows(buf: np.ndarray, height: int, width: int, point_step: int, row_step: int) -> np.ndarray:
    """The point bytes without row padding, (height * width * point_step,) uint8."""
    packed = width * point_step
    need = (height - 1) * row_step + packed if height else 0
    if buf.size < need:
        raise PointCloud2Error(
            f"PointCloud2.data has {buf.size} bytes, layout needs {need} "
            f"(height {height}, row_step {row_step}, width {width}, point_step {point_step})"
        )
    if row_step == packed:
        return buf[: height * packed]
    strided = np.lib.stride_tricks.as_strided(buf, shape=(height, packed), strides=(row_step, 1))
    return np.ascontiguousarray(strided).reshape(-1)


def decode_pointcloud2(
    msg: Any, extra_fields: Sequence[str] = (), *, dtype: type = np.float32
) -> DecodedCloud:
    """Decode a ``sensor_msgs/msg/PointCloud2`` into coordinates and selected fields.

    Args:
        msg: decoded message object (see module docstring).
        extra_fields: names of further fields to return (e.g. ``("intensity", "ring")``).
        dtype: float dtype of ``xyz`` (float32 or float64).

    Returns:
        :class:`DecodedCloud` with ``xyz`` of shape ``(height * width, 3)``.

    Raises:
        PointCloud2Error: missing attribute, inconsistent sizes, unknown datatype, field
            overrunning the point, missing x/y/z or requested field, short data buffer.
    """
    for name in _REQUIRED_ATTRS:
        if not hasattr(msg, name):
            raise PointCloud2Error(f"PointCloud2 message has no attribute '{name}'")
    height, width = _uint(msg, "height"), _uint(msg, "width")
    point_step, row_step = _uint(msg, "point_step"), _uint(msg, "row_step")
    n = height * width
    if n and point_step == 0:
        raise PointCloud2Error("PointCloud2.point_step is 0 for a non-empty cloud")
    if height and row_step < width * point_step:
        raise PointCloud2Error(
            f"PointCloud2.row_step {row_step} < width {width} x point_step {point_step}"
        )
    specs = _field_specs(msg, point_step)
    for name in (*XYZ_FIELDS, *extra_fields):
        if name not in specs:
            raise PointCloud2Error(f"PointCloud2 has no field '{name}' (fields: {sorted(specs)})")
    for name in XYZ_FIELDS:
        if specs[name].count != 1:
            raise PointCloud2Error(f"PointCloud2 field '{name}' must have count 1")
    order = ">" if bool(msg.is_bigendian) else "<"
    wanted = list(dict.fromkeys((*XYZ_FIELDS, *extra_fields)))
    struct = np.dtype(
        {
            "names": wanted,
            "formats": [
                (order + POINTFIELD_DTYPES[specs[k].datatype], (specs[k].count,))
                if specs[k].count > 1
                else order + POINTFIELD_DTYPES[specs[k].datatype]
                for k in wanted
            ],
            "offsets": [specs[k].offset for k in wanted],
            "itemsize": max(point_step, 1),
        }
    )
    points = _rows(_data_bytes(msg.data), height, width, point_step, row_step).view(struct)
    xyz = np.empty((n, 3), dtype=dtype)
    for j, name in enumerate(XYZ_FIELDS):
        xyz[:, j] = points[name]
    extras = {k: points[k].astype(points[k].dtype.newbyteorder("=")) for k in extra_fields}
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    stamp_ns = int(getattr(stamp, "sec", 0)) * 1_000_000_000 + int(getattr(stamp, "nanosec", 0))
    return DecodedCloud(
        xyz,
        extras,
        height,
        width,
        bool(getattr(msg, "is_dense", False)),
        str(getattr(header, "frame_id", "")),
        stamp_ns,
    )
