"""sensor_msgs/PointCloud2 <-> numpy structured arrays.

Reading honours every layout the message allows: field offsets and padding (the dtype gets
the message's point_step as itemsize), ``count`` > 1 (a sub-array field), ``row_step``
larger than width x point_step (rows are gathered), and ``is_bigendian``. When rows are
contiguous the result is a zero-copy view of the message buffer.
"""

from __future__ import annotations

import struct

import numpy as np

from msg_adapters.common import Lookup, as_bytes, byte_field, make_header
from msg_adapters.errors import MessageError
from msg_adapters.msg_types import T_POINT_CLOUD2, T_POINT_FIELD

# sensor_msgs/PointField datatypes
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_TO_NUMPY = {INT8: "i1", UINT8: "u1", INT16: "i2", UINT16: "u2", INT32: "i4", UINT32: "u4",
             FLOAT32: "f4", FLOAT64: "f8"}
_FROM_NUMPY = {np.dtype(v).newbyteorder("<").str[1:]: k for k, v in _TO_NUMPY.items()}


def fields_dtype(fields, point_step: int, bigendian: bool) -> np.dtype:
    """The structured dtype of one point, padding and offsets included."""
    order = ">" if bigendian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        if f.datatype not in _TO_NUMPY:
            raise MessageError(f"PointField {f.name!r} has unknown datatype {f.datatype}")
        if f.count < 1:
            raise MessageError(f"PointField {f.name!r} has count {f.count}")
        base = np.dtype(order + _TO_NUMPY[f.datatype])
        fmt = base if f.count == 1 else np.dtype((base, (int(f.count),)))
        if f.offset + fmt.itemsize > point_step:
            raise MessageError(f"PointField {f.name!r} (offset {f.offset}, {fmt.itemsize} bytes)"
                               f" runs past point_step {point_step}")
        if f.name in names:
            raise MessageError(f"PointField name {f.name!r} appears twice")
        names.append(f.name)
        formats.append(fmt)
        offsets.append(int(f.offset))
    spans = sorted((o, o + fmt.itemsize, n) for o, fmt, n in zip(offsets, formats, names))
    for (_, end, a), (start, _, b) in zip(spans, spans[1:]):
        if start < end:
            raise MessageError(f"PointFields {a!r} and {b!r} overlap (bytes up to {end} and "
                               f"from {start})")
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                         "itemsize": int(point_step)})
    except ValueError as e:
        raise MessageError(f"PointCloud2 fields overlap or are inconsistent: {e}") from e


def cloud_points(msg) -> int | None:
    """height x width of a PointCloud2, read from the message or, for a LazyMessage, from
    its serialised bytes without deserialising them (a huge cloud is never copied); None
    when the bytes are not little-endian CDR of one."""
    raw = getattr(msg, "raw", None)
    if raw is None:
        return int(msg.height) * int(msg.width)
    if len(raw) < 16 or raw[0] != 0 or raw[1] != 1:
        return None
    (n,) = struct.unpack_from("<I", raw, 12)  # header.frame_id's length, NUL included
    off = 16 + n
    off += -(off - 4) % 4  # CDR aligns from the end of the 4-byte encapsulation
    if len(raw) < off + 8:
        return None
    height, width = struct.unpack_from("<II", raw, off)
    return height * width


def pointcloud2_to_array(msg) -> np.ndarray:
    """PointCloud2 -> structured array of shape (height * width,) (organised clouds flatten).

    NaN / inf points are kept as they are; filter with ``np.isfinite`` if needed.
    """
    h, w = int(msg.height), int(msg.width)
    step, row_step = int(msg.point_step), int(msg.row_step)
    if step <= 0 and h * w:
        raise MessageError(f"PointCloud2 point_step must be positive, got {step}")
    dtype = fields_dtype(msg.fields, max(step, 1), bool(msg.is_bigendian))
    if h * w == 0:
        return np.zeros(0, dtype=dtype)
    if row_step < w * step:
        raise MessageError(f"PointCloud2 row_step {row_step} < width {w} x point_step {step}")
    data = as_bytes(msg.data)
    need = (h - 1) * row_step + w * step
    if len(data) < need:
        raise MessageError(f"PointCloud2 data is truncated: {len(data)} bytes, the layout "
                           f"({h} rows of {w} points, row_step {row_step}) needs {need}")
    if row_step == w * step:
        return np.frombuffer(data, dtype=dtype, count=h * w)  # zero copy
    rows = [np.frombuffer(data, dtype=dtype, count=w, offset=r * row_step) for r in range(h)]
    return np.concatenate(rows)


def xyz(points: np.ndarray, finite_only: bool = True) -> np.ndarray:
    """(N, 3) float32 x, y, z of a structured cloud; drops NaN/inf points by default."""
    for f in ("x", "y", "z"):
        if f not in (points.dtype.names or ()):
            raise MessageError(f"PointCloud2 has no field {f!r} (fields: {points.dtype.names})")
        if points.dtype.fields[f][0].shape != ():
            raise MessageError(f"PointCloud2 field {f!r} has count "
                               f"{int(np.prod(points.dtype.fields[f][0].shape))}; x, y, z must "
                               "be single values")
    out = np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float32)
    return out[np.isfinite(out).all(1)] if finite_only else out


def fields_for(dtype: np.dtype, lookup: Lookup) -> list:
    """PointField messages describing a structured dtype (offsets and counts kept)."""
    out = []
    for name in dtype.names:
        fmt, offset = dtype.fields[name][:2]
        base, count = (fmt.subdtype[0], int(np.prod(fmt.subdtype[1]))) if fmt.subdtype else (
            fmt, 1)
        key = base.newbyteorder("<").str[1:]
        if key not in _FROM_NUMPY:
            raise MessageError(f"field {name!r} has dtype {base} that PointCloud2 cannot carry")
        out.append(lookup(T_POINT_FIELD)(
            name=name, offset=int(offset), datatype=_FROM_NUMPY[key], count=count))
    return out


def array_to_pointcloud2(lookup: Lookup, points: np.ndarray, stamp_ns: int, frame_id: str,
                         data: bytes | np.ndarray | None = None, is_dense: bool = False):
    """Structured array -> unorganised PointCloud2 (height 1), little-endian.

    ``data`` may pass the exact payload (e.g. file bytes already in this layout) to avoid a
    copy; it must hold ``len(points) * itemsize`` bytes.
    """
    if points.dtype.names is None:
        raise MessageError("points must be a structured array with named fields")
    payload = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray,
                                                                      memoryview)) else data
    if any(points.dtype.fields[n][0].byteorder == ">" for n in points.dtype.names):
        # The message is little-endian: a big-endian payload is swapped with the points.
        if payload is not None:
            if payload.size != len(points) * points.dtype.itemsize:
                raise MessageError(f"payload of {payload.size} bytes does not hold "
                                   f"{len(points)} points of {points.dtype.itemsize}")
            points = np.frombuffer(payload.tobytes(), dtype=points.dtype)
            payload = None
        points = points.astype(points.dtype.newbyteorder("<"))
    if payload is None:
        payload = np.ascontiguousarray(points).view(np.uint8).reshape(-1)
    n, step = len(points), points.dtype.itemsize
    if payload.size != n * step:
        raise MessageError(f"payload of {payload.size} bytes does not hold {n} points of {step}")
    cls = lookup(T_POINT_CLOUD2)
    return cls(header=make_header(lookup, stamp_ns, frame_id), height=1, width=n,
               fields=fields_for(points.dtype, lookup), is_bigendian=False, point_step=step,
               row_step=n * step, data=byte_field(cls, payload), is_dense=is_dense)
