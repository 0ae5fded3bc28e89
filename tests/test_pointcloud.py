"""PointCloud2 layout packing (bidex_common.pointcloud): round trips and validation, no ROS."""

import struct
from types import SimpleNamespace

import numpy as np
import pytest

from bidex_common.pointcloud import (
    FLOAT32,
    FLOAT64,
    UINT8,
    UINT32,
    Field,
    PackedCloud,
    PointCloudError,
    check_layout,
    pack_cloud,
    to_msg,
    unpack_cloud,
    unpack_msg,
)


def _cloud(n=100, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)).astype(np.float32)
    nrm = rng.normal(size=(n, 3))
    nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
    return pts, nrm, rng.uniform(size=n).astype(np.float32)


def test_round_trip_points_normals_intensity():
    pts, nrm, inten = _cloud(8192)
    packed = pack_cloud(pts, normals=nrm, intensity=inten)
    names = [f.name for f in packed.fields]
    assert names == ["x", "y", "z", "intensity", "normal_x", "normal_y", "normal_z"]
    assert [f.offset for f in packed.fields] == [0, 4, 8, 12, 16, 20, 24]
    assert all(f.datatype == FLOAT32 and f.count == 1 for f in packed.fields)
    assert packed.point_step == 28 and packed.row_step == 28 * 8192
    assert packed.width == 8192 and packed.height == 1 and packed.n_points == 8192
    assert len(packed.data) == 28 * 8192 and packed.is_dense and not packed.is_bigendian
    back = unpack_cloud(packed)
    assert len(back) == 8192
    np.testing.assert_array_equal(back.points, pts)
    np.testing.assert_array_equal(back.normals, nrm)
    np.testing.assert_array_equal(back.intensity, inten)
    assert back.points.dtype == np.float32 and back.points.flags.writeable


def test_round_trip_points_only_and_float64():
    pts, _, _ = _cloud(10)
    back = unpack_cloud(pack_cloud(pts))
    assert back.normals is None and back.intensity is None
    np.testing.assert_array_equal(back.points, pts)
    packed = pack_cloud(pts.astype(np.float64) + 1e-9, dtype=FLOAT64)
    assert packed.point_step == 24 and packed.fields[0].datatype == FLOAT64
    back = unpack_cloud(packed)
    np.testing.assert_allclose(back.values["x"], pts[:, 0].astype(np.float64) + 1e-9)
    # the layout the node writes: x y z + normals, 24 bytes per point
    _, nrm, _ = _cloud(10)
    assert pack_cloud(pts, normals=nrm).point_step == 24


def test_reads_a_foreign_layout_with_padding_order_and_extra_fields():
    # PCL-style: x y z, 4 bytes padding, rgb (uint32), then intensity; 32-byte points
    n = 5
    pts, _, inten = _cloud(n)
    rows = b""
    for i in range(n):
        rows += struct.pack("<fffxxxxIf", *pts[i], 0x00FF8000 + i, inten[i]) + b"\0" * 8
    fields = [Field("rgb", 16, UINT32), Field("x", 0), Field("y", 4), Field("z", 8),
              Field("intensity", 20)]  # fmt: skip
    back = unpack_cloud(fields=fields, point_step=32, data=rows, width=n)
    np.testing.assert_array_equal(back.points, pts)
    np.testing.assert_array_equal(back.intensity, inten)
    assert back.values["rgb"].tolist() == [0x00FF8000 + i for i in range(n)]
    # big endian, 2 rows with row padding
    be = b"".join(struct.pack(">fff", *p) for p in pts[:4])
    data = be[:24] + b"\0\0\0\0" + be[24:] + b"\0\0\0\0"
    back = unpack_cloud(fields=[Field("x", 0), Field("y", 4), Field("z", 8)], point_step=12,
                        data=data, width=2, height=2, row_step=28, is_bigendian=True)
    np.testing.assert_array_equal(back.points, pts[:4])


def test_msg_adapters_duck_typed():
    pts, nrm, _ = _cloud(50)
    msg = to_msg(pack_cloud(pts, normals=nrm), SimpleNamespace, SimpleNamespace, header="h")
    assert msg.header == "h" and msg.point_step == 24 and msg.row_step == 24 * 50
    assert [f.name for f in msg.fields][-1] == "normal_z"
    assert msg.data.typecode == "B" and len(msg.data) == 24 * 50
    back = unpack_msg(msg, require=("x", "y", "z", "normal_x", "normal_y", "normal_z"))
    np.testing.assert_array_equal(back.points, pts)
    np.testing.assert_array_equal(back.normals, nrm)
    with pytest.raises(PointCloudError, match="not a PointCloud2"):
        unpack_msg(SimpleNamespace(fields=[]))


@pytest.mark.parametrize("bad, match", [
    (np.zeros((5, 2)), r"shape \(N, 3\)"),
    (np.zeros(3), r"shape \(N, 3\)"),
    (np.zeros((2, 3, 1)), r"shape \(N, 3\)"),
    (np.array([[0.0, np.nan, 0.0]]), "NaN"),
    (np.array([[0.0, 0.0, np.inf]]), "NaN or inf"),
    (np.zeros((0, 3)), "empty"),
    ("abc", "numeric"),
])  # fmt: skip
def test_pack_rejects_bad_points(bad, match):
    with pytest.raises(PointCloudError, match=match):
        pack_cloud(bad)


def test_pack_rejects_bad_normals_and_intensity():
    pts = np.zeros((4, 3))
    with pytest.raises(PointCloudError, match="normals has 3 rows"):
        pack_cloud(pts, normals=np.zeros((3, 3)))
    with pytest.raises(PointCloudError, match="normals holds 1 rows with NaN"):
        pack_cloud(pts, normals=np.array([[0, 0, 1], [0, 0, 1], [np.nan, 0, 0], [0, 0, 1.0]]))
    with pytest.raises(PointCloudError, match="intensity must have shape"):
        pack_cloud(pts, intensity=np.zeros(5))
    with pytest.raises(PointCloudError, match="intensity holds NaN"):
        pack_cloud(pts, intensity=[0, 1, np.nan, 0])
    assert pack_cloud(np.zeros((0, 3)), allow_empty=True).data == b""
    assert len(unpack_cloud(pack_cloud(np.zeros((0, 3)), allow_empty=True),
                            allow_empty=True)) == 0  # fmt: skip
    with pytest.raises(PointCloudError, match="FLOAT32 or FLOAT64"):
        pack_cloud(pts, dtype=UINT8)


def test_layout_validation():
    xyz = [Field("x", 0), Field("y", 4), Field("z", 8)]
    check_layout(xyz, 12)
    with pytest.raises(PointCloudError, match="overlap"):
        check_layout([Field("x", 0), Field("y", 2), Field("z", 8)], 12)
    with pytest.raises(PointCloudError, match="does not fit"):
        check_layout(xyz, 10)
    with pytest.raises(PointCloudError, match="unknown datatype 9"):
        check_layout([Field("x", 0, 9)], 12)
    with pytest.raises(PointCloudError, match="duplicate"):
        check_layout([Field("x", 0), Field("x", 4)], 12)
    with pytest.raises(PointCloudError, match="count"):
        check_layout([Field("x", 0, FLOAT32, 0)], 12)
    with pytest.raises(PointCloudError, match="point_step"):
        check_layout(xyz, 0)
    with pytest.raises(PointCloudError, match="not a point field"):
        check_layout([object()], 12)


def test_unpack_rejects_wrong_fields_sizes_and_nan():
    pts, nrm, _ = _cloud(6)
    packed = pack_cloud(pts, normals=nrm)
    with pytest.raises(PointCloudError, match=r"missing fields \['intensity'\]"):
        unpack_cloud(packed, require=("x", "y", "z", "intensity"))
    no_z = PackedCloud(packed.fields[:2], packed.point_step, packed.data, packed.width)
    with pytest.raises(PointCloudError, match=r"missing fields \['z'\]"):
        unpack_cloud(no_z)
    short = PackedCloud(packed.fields, packed.point_step, packed.data[:-4], packed.width)
    with pytest.raises(PointCloudError, match="expected row_step"):
        unpack_cloud(short)
    with pytest.raises(PointCloudError, match="row_step"):
        unpack_cloud(fields=packed.fields, point_step=24, data=packed.data, width=6, row_step=20)
    with pytest.raises(PointCloudError, match="count 1"):
        unpack_cloud(fields=[Field("x", 0, FLOAT32, 3), Field("y", 12), Field("z", 16)],
                     point_step=20, data=bytes(20), width=1)  # fmt: skip
    with pytest.raises(PointCloudError, match="empty"):
        unpack_cloud(fields=packed.fields, point_step=24, data=b"", width=0)
    with pytest.raises(PointCloudError, match="need fields"):
        unpack_cloud(fields=packed.fields, point_step=24)
    # NaN: raise by default, or drop
    block = np.frombuffer(packed.data, np.float32).reshape(6, 6).copy()
    block[2, 1] = np.nan
    block[4, 4] = np.inf  # a normal
    bad = PackedCloud(packed.fields, 24, block.tobytes(), 6)
    with pytest.raises(PointCloudError, match="2 of 6 points hold NaN"):
        unpack_cloud(bad)
    kept = unpack_cloud(bad, nan="drop")
    assert len(kept) == 4 and np.isfinite(kept.points).all() and np.isfinite(kept.normals).all()
    np.testing.assert_array_equal(kept.points, pts[[0, 1, 3, 5]])
    assert len(kept.values["x"]) == 4
    all_nan = PackedCloud(packed.fields[:3], 24, np.full((6, 6), np.nan, np.float32).tobytes(), 6)
    with pytest.raises(PointCloudError, match="every point"):
        unpack_cloud(all_nan, nan="drop")
    with pytest.raises(ValueError, match="nan must be"):
        unpack_cloud(packed, nan="keep")
