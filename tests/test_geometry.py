"""One geometry: the optimiser's distance field and MuJoCo's collision shape agree."""

import mujoco
import numpy as np
import pytest
import torch
import trimesh

from bidex_common.objects import ObjectAsset
from bidex_common.objects.asset import mass_properties, sample_surface
from bidex_common.objects.geometry import PartsGeometry, mesh_deviation, surface_disagreement
from bidex_common.objects.primitives import box, wall_sector
from bidex_refine.object_model import ObjectModel

WALL = 0.003  # m: thinner than a grid cell (128 samples over ~0.4 m: 3.5 mm)


def _asset(parts: list[trimesh.Trimesh], name: str) -> ObjectAsset:
    mesh = trimesh.util.concatenate(parts)
    com, inertia = mass_properties(trimesh.util.concatenate([p.convex_hull for p in parts]), 1.0)
    pts, nrm = sample_surface(mesh, seed=0)
    return ObjectAsset(id=f"fixture/{name}", category=name, split="user", mesh=mesh,
                       convex_parts=parts, mass=1.0, com=com, inertia=inertia, points=pts,
                       normals=nrm, geometry_hash=f"fixture-{name}-{WALL}")  # fmt: skip


def thin_tray() -> ObjectAsset:
    """A 30 x 20 cm tray: a 3 mm floor and four 3 mm walls, 4 cm high."""
    lx, ly, h = 0.30, 0.20, 0.04
    parts = [box((lx, ly, WALL), (0, 0, WALL / 2)),
             box((lx, WALL, h), (0, ly / 2 - WALL / 2, h / 2)),
             box((lx, WALL, h), (0, -ly / 2 + WALL / 2, h / 2)),
             box((WALL, ly - 2 * WALL, h), (lx / 2 - WALL / 2, 0, h / 2)),
             box((WALL, ly - 2 * WALL, h), (-lx / 2 + WALL / 2, 0, h / 2))]
    return _asset(parts, "tray")


def thin_bowl(sections: int = 16) -> ObjectAsset:
    """A flared bowl: a 3 mm base disc and a ring of 3 mm wall sectors."""
    a = np.linspace(0, 2 * np.pi, sections + 1)
    parts = [wall_sector(a[i], a[i + 1], 0.0, 0.12, 0.10, 0.10 + WALL, 0.16, 0.16 + WALL)
             for i in range(sections)]
    parts.append(trimesh.creation.cylinder(radius=0.10, height=WALL, sections=32))
    parts[-1].apply_translation((0, 0, WALL / 2))
    return _asset(parts, "bowl")


@pytest.fixture(scope="module", params=["tray", "bowl"])
def thin(request, tmp_path_factory):
    asset = thin_tray() if request.param == "tray" else thin_bowl()
    model = ObjectModel.from_asset(asset, cache_dir=tmp_path_factory.mktemp("grids"))
    return asset, model


def _field(model):
    return lambda q: model.signed_distance(torch.as_tensor(q, dtype=torch.float32)).numpy()


def test_thin_walls_are_resolved(thin):
    asset, model = thin
    geo = PartsGeometry(asset.convex_parts)
    pts, nrm = geo.surface_samples(4000)
    mid = pts - 0.5 * WALL * nrm  # the middle of the wall
    exact = geo.signed_distance(mid)
    inside = exact < -0.0008  # (mid points near an acute edge can leave the part)
    assert inside.mean() > 0.9 and -WALL / 2 - 1e-4 < np.median(exact) < -0.001  # flared: thinner
    depth = _field(model)(mid)
    assert np.abs(depth - exact).max() < 2e-4
    # the grid alone (no near-surface plane field) loses such a wall: part of it reads outside
    from dataclasses import replace

    grid_only = replace(model, part_planes=None, part_bounds=None)
    assert _field(grid_only)(mid[inside]).max() > 0


def test_optimiser_field_agrees_with_the_collision_shape(thin):
    asset, model = thin
    dis = surface_disagreement(PartsGeometry(asset.convex_parts), _field(model), count=5000)
    assert dis["max_mm"] <= 0.5, dis


def test_simulator_depth_matches_the_field_for_spheres_near_the_surface(thin):
    """MuJoCo's own distance between a probe sphere and the object's part geoms equals the
    optimiser's field minus the radius, on both sides of the surface."""
    asset, model = thin
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="obj")
    for k, part in enumerate(asset.convex_parts):
        spec.add_mesh(name=f"p{k}", uservert=part.vertices.astype(np.float32).ravel().tolist(),
                      userface=part.faces.astype(np.int32).ravel().tolist())
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"p{k}")
    probe = spec.worldbody.add_body(name="probe", mocap=True)
    radius = 0.008
    probe.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0])
    m = spec.compile()
    d = mujoco.MjData(m)
    sphere = m.ngeom - 1
    geo = PartsGeometry(asset.convex_parts)
    pts, nrm = geo.surface_samples(200, seed=3)
    offsets = np.random.default_rng(0).uniform(radius - 0.002, radius + 0.003, len(pts))
    centres = pts + offsets[:, None] * nrm
    field = _field(model)(centres)
    fromto = np.zeros(6)
    sim = np.empty(len(centres))
    for i, c in enumerate(centres):
        d.mocap_pos[0] = c
        mujoco.mj_forward(m, d)
        sim[i] = min(mujoco.mj_geomDistance(m, d, g, sphere, 0.05, fromto)
                     for g in range(sphere))  # fmt: skip
    err = (field - radius) - sim
    near = sim < 0.0005  # touching or penetrating: the verdicts that matter
    assert near.sum() > 20 and np.percentile(np.abs(err[near]), 90) < 5e-4
    # The field never reads a probe farther from the object than the simulator does (which
    # would let a penetrating grasp through); near seams between parts, where the nearest
    # feature is a vertex, the face planes read it closer (conservative), measured < 3 mm.
    assert err.max() < 5e-4, err.max()
    assert err.min() > -3e-3, err.min()


def test_mesh_deviation_measures_parts_that_bulge_past_the_mesh():
    """A sphere's collision part is a 12-face hull that lies inside it (gaps) and a box part
    bulges past a sphere mesh by its corners."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    inner = trimesh.creation.icosphere(subdivisions=0, radius=0.1)  # vertices on the sphere
    dev = mesh_deviation(sphere, PartsGeometry([inner]), count=4000)
    assert dev["bulge_max_mm"] < 0.5 and dev["gap_max_mm"] > 10
    outer = box((0.2, 0.2, 0.2))
    dev = mesh_deviation(sphere, PartsGeometry([outer]), count=4000)
    assert dev["gap_max_mm"] < 0.5 and dev["bulge_max_mm"] > 30


def test_user_mesh_import_reports_parts_that_bulge_past_the_mesh(tmp_path, monkeypatch):
    """A closed concave mesh (a torus) is decomposed into convex parts that fill part of the
    hole; the import says by how much. A box imports silently."""
    import warnings

    from bidex_common.objects.user import load_user_mesh

    monkeypatch.setenv("BIDEX_CACHE_DIR", str(tmp_path / "cache"))
    torus = trimesh.creation.torus(major_radius=0.1, minor_radius=0.04)
    torus.export(tmp_path / "torus.stl")
    with pytest.warns(UserWarning, match=r"bulge up to [0-9.]+ mm past the mesh"):
        asset = load_user_mesh(tmp_path / "torus.stl", extent=0.3)
    dev = mesh_deviation(asset.mesh, asset.collision, count=5000)
    assert dev["bulge_max_mm"] > 5.0
    with pytest.warns(UserWarning, match="bulge"):  # the cached asset says it again
        load_user_mesh(tmp_path / "torus.stl", extent=0.3)
    trimesh.creation.box((0.2, 0.1, 0.1)).export(tmp_path / "box.stl")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_user_mesh(tmp_path / "box.stl", extent=0.3)


def test_the_grid_cache_follows_the_collision_parts_not_the_mesh(tmp_path):
    """A decomposition redone finer keeps the mesh (and its geometry_hash) but changes the
    parts the grid samples: the cached grid of the old parts must not be reused for them."""
    from dataclasses import replace

    coarse = thin_tray()
    floor_only = replace(coarse, convex_parts=coarse.convex_parts[:1])
    assert floor_only.geometry_hash == coarse.geometry_hash
    assert floor_only.parts_hash != coarse.parts_hash
    first = ObjectModel.from_asset(coarse, resolution=32, cache_dir=tmp_path)
    second = ObjectModel.from_asset(floor_only, resolution=32, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npy"))) == 2
    wall_top = torch.tensor([[0.0, 0.1 - WALL / 2, 0.039]])  # inside a wall, above the floor
    assert first.signed_distance(wall_top).item() < 0 < second.signed_distance(wall_top).item()
