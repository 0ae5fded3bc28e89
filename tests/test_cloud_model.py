"""Object models from sensed clouds (ObjectModel.from_point_cloud / CloudGeometry in
bidex_refine/object_model.py) and the optional table-plane term of bidex_refine/energy.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bidex_common.objects import load_object
from bidex_refine.energy import EnergyConfig, GraspEnergy, e_table
from bidex_refine.hand_pair import HandPair
from bidex_refine.initializations import initial_state
from bidex_refine.object_model import CloudGeometry, ObjectModel, median_spacing
from bidex_sim_bridge.fixtures import box_asset


def _near_surface(asset, n: int, seed: int, lo: float = 0.002, hi: float = 0.005):
    """Query points lo..hi metres off the surface, half outside and half inside."""
    rng = np.random.default_rng(seed)
    pts, nrm = np.asarray(asset.points, float), np.asarray(asset.normals, float)
    i = rng.integers(len(pts), size=n)
    off = rng.uniform(lo, hi, size=(n, 1)) * rng.choice([-1.0, 1.0], size=(n, 1))
    return pts[i] + nrm[i] * off


@pytest.mark.parametrize("object_id", ["pot/003", "box/000", "kettle/000"])
def test_cloud_sdf_signs_and_values_match_the_exact_sdf_near_the_surface(object_id):
    asset = load_object(object_id)
    geo = CloudGeometry.build(asset.points, asset.normals, object_id=object_id)
    q = _near_surface(asset, 4000, seed=1)
    exact = asset.signed_distance(q)
    approx = geo.signed_distance(q)
    decided = np.abs(exact) > 0.001
    agree = np.mean(np.sign(approx[decided]) == np.sign(exact[decided]))
    assert agree > 0.98, (object_id, agree)
    assert np.abs(approx - exact).mean() < 1e-3  # surfels: no half-spacing floor
    # on the sampled surface itself the distance is zero (the point distance would not be)
    assert np.abs(geo.signed_distance(np.asarray(asset.points[:500], float))).max() < 1e-6


def test_cloud_sdf_far_away_is_about_the_true_distance():
    asset = load_object("box/000")
    geo = CloudGeometry.build(asset.points, asset.normals)
    far = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -0.8]])
    np.testing.assert_allclose(geo.signed_distance(far), asset.signed_distance(far), atol=0.01)


def test_grid_from_a_cloud_follows_the_exact_sdf_and_its_normals():
    box = box_asset()  # 0.16 x 0.12 x 0.12 m, exact geometry
    model = ObjectModel.from_point_cloud(box.points, box.normals, object_id="cloud/box",
                                         resolution=64)  # fmt: skip
    q = _near_surface(box, 3000, seed=2, lo=0.004, hi=0.01)
    exact = box.signed_distance(q)
    grid = model.signed_distance(torch.as_tensor(q, dtype=torch.float32)).numpy()
    assert np.mean(np.sign(grid) == np.sign(exact)) > 0.98
    assert np.abs(grid - exact).mean() < 2e-3
    x = torch.tensor([[0.09, 0.01, 0.0], [0.0, 0.0, 0.068], [-0.02, 0.066, 0.01]],
                     requires_grad=True)  # fmt: skip
    model.signed_distance(x).sum().backward()
    np.testing.assert_allclose(x.grad.numpy(), [[1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=0.1)
    assert model.object_id == "cloud/box"
    assert model.radius == pytest.approx(np.linalg.norm([0.16, 0.12, 0.12]) / 2, rel=0.02)


@pytest.mark.parametrize("stride", [2, 3])
def test_a_banded_cloud_grid_is_exact_near_the_surface_and_close_elsewhere(stride):
    from bidex_refine.object_model import EXACT_BAND_M, _sample_grid, grid_box

    asset = load_object("pot/003")  # curved walls, a handle: seams in the nearest-normal sign
    geo = CloudGeometry.build(asset.points[::4], asset.normals[::4], object_id="cloud/pot")
    lo = geo.bounds[0] - 0.05
    hi, _ = grid_box(lo, geo.bounds[1] + 0.05, 48)
    full = _sample_grid(geo, lo, hi, 48)
    banded = _sample_grid(geo, lo, hi, 48, coarse_stride=stride)
    assert banded.shape == full.shape
    near = np.abs(full[0]) < EXACT_BAND_M
    assert near.sum() > 1000
    np.testing.assert_array_equal(banded[0][near], full[0][near])
    np.testing.assert_allclose(banded[1:, near], full[1:, near], atol=0.2)  # normals: 1-sided
    far_error = np.abs(banded[0] - full[0])[~near]
    assert np.median(far_error) < 1e-3 and 0 < far_error.max()  # interpolated, not copied


def test_missing_normals_are_estimated_outward():
    box = box_asset()
    geo = CloudGeometry.build(box.points, None)
    agree = np.einsum("ij,ij->i", geo.normals, np.asarray(box.normals, float))
    # within normal_radius (2 cm) of an edge local PCA tilts: a wide band on a 12 cm box
    assert np.median(agree) > 0.999 and np.mean(agree > 0.9) > 0.85 and (agree > 0).all()
    q = _near_surface(box, 2000, seed=3, lo=0.003, hi=0.006)
    assert np.mean(np.sign(geo.signed_distance(q)) == np.sign(box.signed_distance(q))) > 0.97


def _box_view(keep) -> tuple[np.ndarray, np.ndarray]:
    box = box_asset()  # 0.16 x 0.12 x 0.12 m about the origin
    pts, nrm = np.asarray(box.points, float), np.asarray(box.normals, float)
    seen = keep(nrm)
    return pts[seen], nrm[seen]


def test_hull_clip_closes_the_unseen_side_of_a_single_view():
    # a camera in front (+x) and above (+z) sees the front and the top faces only
    pts, nrm = _box_view(lambda n: (n[:, 0] > 0.5) | (n[:, 2] > 0.5))
    behind = np.array([[-0.15, 0.0, 0.0], [-0.12, 0.0, -0.05]])  # outside, behind the box
    phantom = CloudGeometry.build(pts, nrm, hull_clip=False).signed_distance(behind)
    assert (phantom < 0).all()  # without the hull the hidden side is solid to the grid edge
    # the hull of the two seen faces is a wedge: its slanted back face (top-back edge to
    # front-bottom edge, outward normal (-0.6, 0, -0.8)) closes the hidden side
    clipped = CloudGeometry.build(pts, nrm).signed_distance(behind)
    np.testing.assert_allclose(clipped, [0.09, 0.112], atol=0.005)
    # resting on a table at the box bottom (z = -0.06), the hull reaches down to it: the box
    inside = np.array([[0.0, 0.0, 0.0], [-0.06, 0.0, -0.04]])
    on_table = CloudGeometry.build(pts, nrm, support_z=-0.06)
    np.testing.assert_allclose(on_table.signed_distance(behind), [0.07, 0.04], atol=0.005)
    assert (on_table.signed_distance(inside) < 0).all()


def test_support_plane_extends_the_hull_down_to_the_table():
    # only the top face is seen (a flat cloud: no hull of its own) of a box on a table at z =
    # -0.06; the object is taken to fill the space under it down to the table
    pts, nrm = _box_view(lambda n: n[:, 2] > 0.5)
    flat = CloudGeometry.build(pts, nrm)
    assert flat.hull_planes is None  # degenerate hull: not clipped, never an error
    geo = CloudGeometry.build(pts, nrm, support_z=-0.06)
    q = np.array([[0.0, 0.0, 0.0], [0.05, 0.03, -0.05], [0.2, 0.0, 0.0], [0.0, 0.0, -0.1],
                  [0.0, 0.1, -0.03]])  # fmt: skip
    d = geo.signed_distance(q)
    assert d[0] < 0 and d[1] < 0  # under the seen top face, above the table
    np.testing.assert_allclose(d[2:], [0.12, 0.04, 0.04], atol=0.005)  # beside / below it
    assert geo.geometry_hash != flat.geometry_hash


def test_cloud_grid_cache_is_opt_in_and_reloads_identically(tmp_path):
    box = box_asset()
    a = ObjectModel.from_point_cloud(box.points, box.normals, resolution=20)
    assert not list(tmp_path.glob("*.npy"))
    b = ObjectModel.from_point_cloud(box.points, box.normals, resolution=20, cache=True,
                                     cache_dir=tmp_path)  # fmt: skip
    c = ObjectModel.from_point_cloud(box.points, box.normals, resolution=20, cache=True,
                                     cache_dir=tmp_path)  # fmt: skip
    assert len(list(tmp_path.glob("*.npy"))) == 1
    assert torch.equal(a.volume, b.volume) and torch.equal(b.volume, c.volume)


def test_bad_clouds_are_clear_errors():
    box = box_asset()
    pts, nrm = np.asarray(box.points, float), np.asarray(box.normals, float)
    bad = pts.copy()
    bad[4, 2] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        CloudGeometry.build(bad, nrm)
    with pytest.raises(ValueError, match="at least"):
        CloudGeometry.build(pts[:5], nrm[:5])
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        CloudGeometry.build(pts[:, :2], None)
    zero = nrm.copy()
    zero[0] = 0.0
    with pytest.raises(ValueError, match="zero-length"):
        CloudGeometry.build(pts, zero)
    with pytest.raises(ValueError, match="normals for"):
        CloudGeometry.build(pts, nrm[:-1])


def test_median_spacing():
    grid = np.stack(np.meshgrid(np.arange(5), np.arange(5), [0.0]), -1).reshape(-1, 3) * 0.01
    assert median_spacing(grid) == pytest.approx(0.01)
    assert median_spacing(np.vstack([grid, grid])) == pytest.approx(0.01)  # duplicates ignored


# ------------------------------------------------------------------ the table term


def test_table_term_penalises_probes_below_the_plane():
    probes = torch.tensor([[[[0.0, 0.0, 0.05], [0.0, 0.0, 0.004], [0.0, 0.0, -0.01]]] * 2])
    radius = torch.tensor([[0.005, 0.005, 0.0]] * 2)
    out = e_table(probes, radius, table_height=0.0, margin=0.0)
    # above (0), sphere bottom 1 mm into the table, a radius-0 probe 1 cm below
    np.testing.assert_allclose(out.numpy(), [[0.001 + 0.01] * 2], atol=1e-7)
    assert e_table(probes, radius, 0.1, 0.0)[0, 0].item() == pytest.approx(
        (0.1 + 0.005 - 0.05) + (0.1 + 0.005 - 0.004) + 0.11)  # fmt: skip
    f64 = torch.float64
    p = torch.randn(1, 2, 6, 3, dtype=f64, generator=torch.Generator().manual_seed(0)) * 0.02
    r = torch.full((2, 6), 0.004, dtype=f64)
    assert torch.autograd.gradcheck(lambda x: e_table(x, r, 0.0, 0.001),
                                    (p.requires_grad_(),))  # fmt: skip


def test_table_term_is_off_by_default_and_pushes_a_low_hand_up():
    box = box_asset()
    model = ObjectModel.from_asset(box, resolution=24)
    hands = HandPair()
    pos = np.array([[[0.0, -0.2, -0.05], [0.0, 0.2, 0.1]]])  # right hand low, left high
    rot = np.tile(np.eye(3), (1, 2, 1, 1))
    pose, idx = initial_state(hands, pos, rot, np.zeros((1, 2, 22)), 0)
    default = GraspEnergy(model, EnergyConfig(), hands)
    assert "table" not in default.terms(pose, idx)  # existing results are unchanged
    table = GraspEnergy(model, EnergyConfig(w_table=100.0, table_height=0.0), hands)
    terms = table.terms(pose, idx)
    assert terms["table"][0, 0] > 0 and terms["table"][0, 1] == 0
    base = default(pose, idx)
    np.testing.assert_allclose((table(pose, idx) - base).detach().numpy(),
                               100.0 * terms["table"].numpy(), rtol=1e-5)  # fmt: skip
    p = pose.clone().requires_grad_(True)
    table(p, idx).sum().backward()
    assert p.grad[0, 0, 2] < 0  # descending the energy raises the low hand
