import numpy as np
import pytest

from stereotwin.twins.closing import close_packing
from stereotwin.twins.descriptors3d import describe_mesh, describe_voxels
from stereotwin.twins.mesh import read_glb, voxels_to_mesh, write_glb


def _voxel_box(vox, origin, v):
    """Bounding box (xyz, nm) of the voxel cubes."""
    idx = np.argwhere(vox)
    lo = origin + idx.min(axis=0) * v - v / 2
    hi = origin + idx.max(axis=0) * v + v / 2
    return np.array([lo[::-1], hi[::-1]])


@pytest.fixture(scope="module")
def particle():
    rng = np.random.default_rng(11)
    v = 0.1
    centres = rng.uniform(-1.5, 1.5, (25, 3))
    vox, origin = close_packing(centres, 0.8, 0.3, voxel_size_nm=v)
    return vox, origin, v


@pytest.mark.parametrize("step", [1, 2, None])
def test_glb_round_trip_volume_bbox_metadata(tmp_path, particle, step):
    vox, origin, v = particle
    d = describe_voxels(vox, v)
    mesh = voxels_to_mesh(vox, voxel_size_nm=v, origin_nm=origin, step=step,
                          triangle_budget=20_000)
    assert mesh.is_watertight and mesh.volume > 0
    assert len(mesh.faces) <= 20_000
    meta = {"model": "test", "twin_index": 3, "seed": 12345, "voxel_size_nm": v,
            "descriptors": d}
    path = write_glb(mesh, tmp_path / "t.glb", meta)
    loaded, back = read_glb(path)
    # volume: voxel count vs the mesh's signed volume; marching cubes at level 0.5 and
    # quadric decimation keep it to a few 0.1% (issue: within 1%)
    assert abs(loaded.volume) == pytest.approx(d["volume_nm3"], rel=0.01)
    # bounding box: the isosurface passes half a voxel outside the extreme voxel centres,
    # i.e. on the voxel cubes' faces; block averaging (step s) moves it by < s voxels
    s = step or 1
    assert np.abs(loaded.bounds - _voxel_box(vox, origin, v)).max() <= s * v + 1e-6
    assert back["twin_index"] == 3 and back["seed"] == 12345 and back["model"] == "test"
    assert back["descriptors"]["volume_nm3"] == pytest.approx(d["volume_nm3"])
    assert back["length_unit"] == "nm" and back["voxel_size_nm"] == v


def test_mesh_area_reads_high_like_marching_cubes(particle):
    # READING 14: marching cubes on the voxels reads higher than the 13-direction
    # estimator (staircase); a comparison, not the estimator
    vox, origin, v = particle
    d = describe_voxels(vox, v)
    m = describe_mesh(voxels_to_mesh(vox, voxel_size_nm=v, origin_nm=origin, step=1,
                                     triangle_budget=None))
    assert m["surface_area_nm2"] > d["surface_area_nm2"]
    assert m["volume_nm3"] == pytest.approx(d["volume_nm3"], rel=0.01)


def test_mesh_axes_are_xyz():
    v = 0.1
    vox = np.zeros((12, 22, 42), bool)  # z, y, x extents 1, 2, 4 nm
    vox[1:11, 1:21, 1:41] = True
    m = voxels_to_mesh(vox, voxel_size_nm=v, step=1, triangle_budget=None)
    ext = m.bounds[1] - m.bounds[0]
    assert ext == pytest.approx([4.0, 2.0, 1.0], abs=1e-9)  # x, y, z
