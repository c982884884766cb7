"""The one PLY/PCD layout: read back exactly here, and by name through both Open3D readers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.cloudio import (
    KNOWN_FIELDS,
    cloud_records,
    read_cloud,
    read_kitti_bin,
    write_cloud,
    write_kitti_bin,
)


def _cloud(rng, n: int = 1000) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    xyz = rng.normal(0, 20, (n, 3)).astype(np.float32)
    intensity = rng.integers(0, 256, n).astype(np.uint8)
    fields = {
        "frame": rng.integers(0, 2**31 - 1, n),  # given out of order, int64: stored int32
        "dop": rng.random(n).astype(np.float32),
        "aop": rng.uniform(-90, 90, n),  # float64: stored float32
        "edge": rng.random(n) < 0.1,  # bool: stored uint8
        "source": rng.integers(0, 3, n).astype(np.uint8),
        "visible": rng.random(n) < 0.5,
        "point_index": rng.integers(0, 102_400, n).astype(np.int32),
    }
    return xyz, intensity, fields


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_every_field_reads_back_by_name_in_both_open3d_readers(tmp_path: Path, rng, suffix) -> None:
    import open3d as o3d

    xyz, intensity, fields = _cloud(rng)
    path = tmp_path / f"c{suffix}"
    assert write_cloud(path, xyz, intensity, fields=fields) == len(xyz)

    ours = read_cloud(path)
    np.testing.assert_array_equal(ours.xyz, xyz)
    np.testing.assert_array_equal(ours.intensity, intensity.astype(np.float32))
    # Known fields in the layout's order whatever order they were given in.
    assert list(ours.fields) == list(KNOWN_FIELDS)
    for name, values in fields.items():
        np.testing.assert_array_equal(ours.fields[name], values.astype(KNOWN_FIELDS[name]), name)

    tensor = o3d.t.io.read_point_cloud(str(path))
    assert set(tensor.point) == {"positions", "intensity", *fields}
    np.testing.assert_array_equal(tensor.point.positions.numpy(), xyz)
    np.testing.assert_array_equal(tensor.point.intensity.numpy()[:, 0], intensity)
    for name, values in fields.items():
        got = tensor.point[name].numpy()[:, 0]
        np.testing.assert_array_equal(got, values.astype(KNOWN_FIELDS[name]), name)

    legacy = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(legacy.points), xyz.astype(np.float64))


def test_own_fields_follow_and_take_the_nearest_kept_type(tmp_path: Path, rng) -> None:
    import open3d as o3d

    xyz = rng.normal(0, 1, (10, 3))
    rec = cloud_records(xyz, np.zeros(10), {"range_m": np.arange(10.0), "hits": np.arange(10)})
    assert rec.dtype.names == ("x", "y", "z", "intensity", "range_m", "hits")
    assert (rec.dtype["range_m"], rec.dtype["hits"]) == (np.float32, np.int32)
    hits = np.arange(10, dtype=np.uint64)
    write_cloud(tmp_path / "o.ply", xyz, np.zeros(10), fields={"hits": hits})
    assert o3d.t.io.read_point_cloud(str(tmp_path / "o.ply")).point.hits.numpy()[9, 0] == 9


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"xyz_m": np.zeros((3, 2))}, "xyz_m"),
        ({"intensity": np.zeros(4)}, "intensity"),
        ({"fields": {"x": np.zeros(3)}}, "'x'"),
        ({"fields": {"Bad-Name": np.zeros(3)}}, "Bad-Name"),
        ({"fields": {"frame": np.array([0, 1, 2**40])}}, "'frame' spans"),
        ({"fields": {"edge": np.array([0.5, 1, 0])}}, "'edge'.*integers"),
        ({"fields": {"note": np.array(["a", "b", "c"])}}, "'note'"),
    ],
)
def test_bad_arrays_are_refused_naming_the_field(tmp_path: Path, kwargs, match) -> None:
    args = {"xyz_m": np.zeros((3, 3)), "intensity": np.zeros(3), **kwargs}
    with pytest.raises(ValueError, match=match):
        write_cloud(tmp_path / "c.ply", args.pop("xyz_m"), args.pop("intensity"), **args)
    assert not list(tmp_path.iterdir())


def test_unknown_suffix_and_short_file_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown format"):
        write_cloud(tmp_path / "c.xyz", np.zeros((1, 3)), np.zeros(1))
    write_cloud(tmp_path / "c.ply", np.zeros((5, 3)), np.zeros(5))
    data = (tmp_path / "c.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-3])
    with pytest.raises(ValueError, match="shorter"):
        read_cloud(tmp_path / "t.ply")


def test_kitti_bin_is_flat_float32_xyzr(tmp_path: Path, rng) -> None:
    xyz, intensity, _ = _cloud(rng, 50)
    path = tmp_path / "000000.bin"
    write_kitti_bin(path, xyz, intensity)
    flat = np.fromfile(path, dtype="<f4").reshape(-1, 4)  # how KITTI's own tools read it
    np.testing.assert_array_equal(flat[:, :3], xyz)
    np.testing.assert_array_equal(flat[:, 3], intensity)
    back = read_kitti_bin(path)
    np.testing.assert_array_equal(back.xyz, xyz)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("ascii_", [True, False], ids=["ascii", "binary"])
def test_reads_what_open3d_writes(tmp_path: Path, rng, suffix, ascii_) -> None:
    import open3d as o3d

    xyz = rng.normal(0, 5, (40, 3)).astype(np.float32)
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
    pc.point.intensity = o3d.core.Tensor(rng.random((40, 1)).astype(np.float32))
    path = tmp_path / f"o{suffix}"
    assert o3d.t.io.write_point_cloud(str(path), pc, write_ascii=ascii_)
    got = read_cloud(path)
    tol = 1e-5 if ascii_ else 0  # ASCII keeps some digits only
    np.testing.assert_allclose(got.xyz, xyz, rtol=tol, atol=tol)
    np.testing.assert_allclose(got.intensity, pc.point.intensity.numpy()[:, 0], rtol=tol, atol=tol)
