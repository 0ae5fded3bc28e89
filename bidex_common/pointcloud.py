"""PointCloud2 layout packing without ROS: numpy arrays <-> (fields, point_step, bytes).

``sensor_msgs/PointCloud2`` stores ``height * width`` points of ``point_step`` bytes each in
``data``; ``fields`` says where each named value sits in a point (``offset``), its type
(``datatype``, the ``sensor_msgs/PointField`` constants below) and ``count``. This module
packs (N, 3) points plus optional normals and intensity into that layout and reads any such
layout back (any field order, padding, float32 or float64, either byte order), with the
checks a node needs before trusting a cloud: known field types, fields inside the point and
not overlapping, ``data`` the size the header promises, required fields present, and finite
values.

>>> import numpy as np
>>> packed = pack_cloud(np.zeros((4, 3)), normals=np.tile([0.0, 0.0, 1.0], (4, 1)))
>>> [f.name for f in packed.fields], packed.point_step, len(packed.data)
(['x', 'y', 'z', 'normal_x', 'normal_y', 'normal_z'], 24, 96)
>>> unpack_cloud(packed).normals[0].tolist()
[0.0, 0.0, 1.0]

The ROS adapters (node.py, the client) only copy attributes: :func:`to_msg` fills a message
given the ``PointCloud2`` and ``PointField`` classes, :func:`unpack_msg` reads a received
message (duck-typed, so this module never imports ROS).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

# sensor_msgs/PointField datatype constants
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPES: dict[int, np.dtype] = {
    INT8: np.dtype("i1"), UINT8: np.dtype("u1"), INT16: np.dtype("i2"),
    UINT16: np.dtype("u2"), INT32: np.dtype("i4"), UINT32: np.dtype("u4"),
    FLOAT32: np.dtype("f4"), FLOAT64: np.dtype("f8"),
}  # fmt: skip
XYZ = ("x", "y", "z")
NORMALS = ("normal_x", "normal_y", "normal_z")
INTENSITY = "intensity"


class PointCloudError(ValueError):
    """A cloud that cannot be packed or trusted (the message says why)."""


@dataclass(frozen=True)
class Field:
    """One ``sensor_msgs/PointField``: ``count`` values of ``datatype`` at byte ``offset``."""

    name: str
    offset: int
    datatype: int = FLOAT32
    count: int = 1

    @property
    def size(self) -> int:
        return DATATYPES[self.datatype].itemsize * self.count


@dataclass(frozen=True)
class PackedCloud:
    """The layout and bytes of a ``sensor_msgs/PointCloud2`` (no header)."""

    fields: tuple[Field, ...]
    point_step: int
    data: bytes
    width: int
    height: int = 1
    is_bigendian: bool = False
    is_dense: bool = True

    @property
    def row_step(self) -> int:
        return self.point_step * self.width

    @property
    def n_points(self) -> int:
        return self.width * self.height


@dataclass(frozen=True)
class Cloud:
    """A cloud read back: (N, 3) float32 points, optional normals (N, 3) and intensity (N,),
    and every field by name (``values``; (N,) or (N, count), the stored dtype)."""

    points: np.ndarray
    normals: np.ndarray | None = None
    intensity: np.ndarray | None = None
    values: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.points)


def _as_xyz(name: str, a, n: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PointCloudError(f"{name} must be numeric, got {type(a).__name__}") from exc
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise PointCloudError(f"{name} must have shape (N, 3), got {arr.shape}")
    if n is not None and len(arr) != n:
        raise PointCloudError(f"{name} has {len(arr)} rows, the points {n}")
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).any(1).sum())
        raise PointCloudError(f"{name} holds {bad} rows with NaN or inf")
    return arr


def pack_cloud(
    points,
    normals=None,
    intensity=None,
    *,
    allow_empty: bool = False,
    dtype: int = FLOAT32,
) -> PackedCloud:
    """Pack (N, 3) ``points`` [+ (N, 3) ``normals``] [+ (N,) ``intensity``] as contiguous
    fields ``x y z [intensity] [normal_x normal_y normal_z]`` of ``dtype`` (FLOAT32 or
    FLOAT64), little endian, one row (``height`` 1), dense.

    Raises :class:`PointCloudError` for wrong shapes, NaN/inf values and (unless
    ``allow_empty``) an empty cloud."""
    if dtype not in (FLOAT32, FLOAT64):
        raise PointCloudError("dtype must be FLOAT32 or FLOAT64")
    pts = _as_xyz("points", points)
    n = len(pts)
    if n == 0 and not allow_empty:
        raise PointCloudError("empty cloud: no points")
    columns: list[tuple[str, np.ndarray]] = [(k, pts[:, i]) for i, k in enumerate(XYZ)]
    if intensity is not None:
        inten = np.asarray(intensity, dtype=np.float64)
        if inten.ndim == 2 and inten.shape[1] == 1:
            inten = inten[:, 0]
        if inten.shape != (n,):
            raise PointCloudError(f"intensity must have shape ({n},), got {inten.shape}")
        if not np.isfinite(inten).all():
            raise PointCloudError("intensity holds NaN or inf")
        columns.append((INTENSITY, inten))
    if normals is not None:
        nrm = _as_xyz("normals", normals, n)
        columns += [(k, nrm[:, i]) for i, k in enumerate(NORMALS)]
    item = DATATYPES[dtype].newbyteorder("<")
    fields = tuple(Field(name, i * item.itemsize, dtype, 1) for i, (name, _) in enumerate(columns))
    block = np.empty((n, len(columns)), dtype=item)
    for i, (_, col) in enumerate(columns):
        block[:, i] = col
    return PackedCloud(fields, item.itemsize * len(columns), block.tobytes(), width=n)


def _field_of(f) -> Field:
    try:
        return Field(str(f.name), int(f.offset), int(f.datatype), int(f.count))
    except (AttributeError, TypeError, ValueError) as exc:
        raise PointCloudError(f"not a point field: {f!r}") from exc


def check_layout(fields: Sequence[Field], point_step: int) -> tuple[Field, ...]:
    """Validate a field layout: known types, count >= 1, unique names, every field inside the
    point and no two overlapping. Returns the fields as :class:`Field` (any order kept)."""
    fs = tuple(f if isinstance(f, Field) else _field_of(f) for f in fields)
    if point_step <= 0:
        raise PointCloudError(f"point_step must be positive, got {point_step}")
    names = [f.name for f in fs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise PointCloudError(f"duplicate fields {dup}")
    spans = []
    for f in fs:
        if not f.name:
            raise PointCloudError("a field has an empty name")
        if f.datatype not in DATATYPES:
            raise PointCloudError(f"field {f.name!r}: unknown datatype {f.datatype}")
        if f.count < 1:
            raise PointCloudError(f"field {f.name!r}: count must be >= 1, got {f.count}")
        if f.offset < 0 or f.offset + f.size > point_step:
            raise PointCloudError(f"field {f.name!r} (offset {f.offset}, {f.size} bytes) does "
                                  f"not fit in point_step {point_step}")  # fmt: skip
        spans.append((f.offset, f.offset + f.size, f.name))
    spans.sort()
    for (_, end, a), (start, _, b) in zip(spans, spans[1:], strict=False):
        if start < end:
            raise PointCloudError(f"fields {a!r} and {b!r} overlap")
    return fs


def unpack_cloud(
    packed: PackedCloud | None = None,
    *,
    fields: Sequence | None = None,
    point_step: int | None = None,
    data: bytes | bytearray | memoryview | None = None,
    width: int | None = None,
    height: int = 1,
    row_step: int | None = None,
    is_bigendian: bool = False,
    require: Iterable[str] = XYZ,
    nan: str = "raise",
    allow_empty: bool = False,
) -> Cloud:
    """Read a cloud back: either a :class:`PackedCloud` or its parts as keywords.

    ``require``: field names that must be present (default x y z); ``normals`` /
    ``intensity`` are returned when all their fields are there. ``nan``: ``"raise"`` (a
    :class:`PointCloudError` for any non-finite x/y/z/normal/intensity) or ``"drop"`` (drop
    those points, as consumers of a non-dense cloud do). ``row_step`` may exceed
    ``point_step * width`` (row padding)."""
    if packed is not None:
        fields, point_step, data = packed.fields, packed.point_step, packed.data
        width, height, is_bigendian = packed.width, packed.height, packed.is_bigendian
        row_step = packed.row_step
    if fields is None or point_step is None or data is None or width is None:
        raise PointCloudError("need fields, point_step, data and width")
    if nan not in ("raise", "drop"):
        raise ValueError("nan must be 'raise' or 'drop'")
    point_step, width, height = int(point_step), int(width), int(height)
    fs = check_layout(fields, point_step)
    have = {f.name: f for f in fs}
    missing = [r for r in require if r not in have]
    if missing:
        raise PointCloudError(f"missing fields {missing}; cloud has {sorted(have)}")
    if width < 0 or height < 0:
        raise PointCloudError(f"negative size {width} x {height}")
    row_step = point_step * width if row_step is None else int(row_step)
    if row_step < point_step * width:
        raise PointCloudError(f"row_step {row_step} < point_step {point_step} x width {width}")
    buf = memoryview(data).cast("B")
    if len(buf) != row_step * height:
        raise PointCloudError(f"data holds {len(buf)} bytes, expected row_step {row_step} x "
                              f"height {height} = {row_step * height}")  # fmt: skip
    n = width * height
    if n == 0 and not allow_empty:
        raise PointCloudError("empty cloud: no points")
    order = ">" if is_bigendian else "<"
    dt = np.dtype({
        "names": [f.name for f in fs],
        "formats": [(DATATYPES[f.datatype].newbyteorder(order), (f.count,)) if f.count > 1
                    else DATATYPES[f.datatype].newbyteorder(order) for f in fs],
        "offsets": [f.offset for f in fs],
        "itemsize": point_step,
    })  # fmt: skip
    if n == 0:
        rec = np.zeros(0, dtype=dt)
    elif row_step == point_step * width:
        rec = np.frombuffer(buf, dtype=dt, count=n)
    else:
        rows = np.frombuffer(buf, dtype=np.uint8).reshape(height, row_step)
        rec = np.ascontiguousarray(rows[:, : point_step * width]).view(dt).reshape(-1)
    for name in (*XYZ, *NORMALS, INTENSITY):
        if name in have and have[name].count != 1:
            raise PointCloudError(f"field {name!r} must have count 1, got {have[name].count}")
    values = {f.name: np.array(rec[f.name]) for f in fs}
    if not all(k in have for k in XYZ):
        raise PointCloudError(f"missing fields {[k for k in XYZ if k not in have]}")
    points = np.column_stack([values[k] for k in XYZ]).astype(np.float32).reshape(n, 3)
    normals = (np.column_stack([values[k] for k in NORMALS]).astype(np.float32).reshape(n, 3)
               if all(k in have for k in NORMALS) else None)  # fmt: skip
    intensity = values[INTENSITY].astype(np.float32) if INTENSITY in have else None
    finite = np.isfinite(points).all(1)
    if normals is not None:
        finite &= np.isfinite(normals).all(1)
    if intensity is not None:
        finite &= np.isfinite(intensity)
    if not finite.all():
        if nan == "raise":
            raise PointCloudError(f"{int((~finite).sum())} of {n} points hold NaN or inf")
        points = points[finite]
        normals = normals[finite] if normals is not None else None
        intensity = intensity[finite] if intensity is not None else None
        values = {k: v[finite] for k, v in values.items()}
        if len(points) == 0 and not allow_empty:
            raise PointCloudError("empty cloud: every point holds NaN or inf")
    return Cloud(points, normals, intensity, values)


# ------------------------------------------------------------------ ROS adapters (duck-typed)


def to_msg(packed: PackedCloud, msg_cls, field_cls, header=None):
    """A ``msg_cls`` (sensor_msgs/PointCloud2) filled from ``packed``; ``field_cls`` is
    sensor_msgs/PointField. ``data`` goes in as an ``array('B')`` (rosidl's fast path)."""
    import array

    msg = msg_cls()
    if header is not None:
        msg.header = header
    msg.height, msg.width = packed.height, packed.width
    msg.fields = [field_cls(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                  for f in packed.fields]  # fmt: skip
    msg.is_bigendian = bool(packed.is_bigendian)
    msg.point_step, msg.row_step = packed.point_step, packed.row_step
    msg.data = array.array("B", packed.data)
    msg.is_dense = bool(packed.is_dense)
    return msg


def unpack_msg(msg, **kw) -> Cloud:
    """:func:`unpack_cloud` of a received ``sensor_msgs/PointCloud2`` (any object with its
    attributes); keywords as for :func:`unpack_cloud` (``require``, ``nan``, ...)."""
    try:
        parts = dict(fields=list(msg.fields), point_step=msg.point_step, data=msg.data,
                     width=msg.width, height=msg.height, row_step=msg.row_step,
                     is_bigendian=bool(msg.is_bigendian))  # fmt: skip
    except AttributeError as exc:
        raise PointCloudError(f"not a PointCloud2: {exc}") from exc
    return unpack_cloud(**parts, **kw)


def estimate_normals(points: np.ndarray, radius: float = 0.015, max_nn: int = 30,
                     orient: str = "centroid", viewpoint=None) -> np.ndarray:  # fmt: skip
    """Unit normals (N, 3) float32 by local PCA (open3d, neighbours within ``radius`` metres,
    at most ``max_nn``), oriented away from the centroid (``orient="centroid"``) or towards
    ``viewpoint`` (``orient="camera"``); isolated points get the orientation direction.
    The one recipe the perception node, the affordance node and the cloud's distance field
    share."""
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    nrm = np.asarray(pcd.normals, dtype=np.float64)
    if len(nrm) != len(pts):  # open3d leaves normals empty only for empty clouds
        raise ValueError("normal estimation failed")
    if orient == "centroid":
        ref = pts - pts.mean(0)
    elif orient == "camera":
        if viewpoint is None:
            raise ValueError('orient="camera" needs a viewpoint')
        ref = np.asarray(viewpoint, dtype=float) - pts
    else:
        raise ValueError(f"orient must be 'centroid' or 'camera', got {orient!r}")
    flip = np.einsum("ij,ij->i", nrm, ref) < 0
    nrm[flip] *= -1
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    bad = length[:, 0] < 1e-9
    nrm[bad] = ref[bad] / np.maximum(np.linalg.norm(ref[bad], axis=1, keepdims=True), 1e-12)
    nrm[~bad] /= length[~bad]
    return nrm.astype(np.float32)
