"""The bidex command as a user runs it: outputs, JSON contracts, clear errors."""

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from bidex.cli import main
from bidex_sim_bridge.fixtures import palm_clamp


def test_console_script_help_runs():
    out = subprocess.run([sys.executable, "-m", "bidex", "--help"], capture_output=True,
                         text=True, check=True)  # fmt: skip
    for sub in ("objects", "validate", "synth", "bench", "demo"):
        assert sub in out.stdout


def test_objects_json_contract_and_render(tmp_path, capsys):
    path = tmp_path / "objs.json"
    assert main(["objects", "--split", "novel", "--json", str(path)]) == 0
    rows = json.loads(path.read_text())
    assert len(rows) == 16 and {r["category"] for r in rows} == {"lamp", "basket"}
    assert set(rows[0]) == {"id", "category", "split", "extent_m", "mass_kg"}
    assert main(["objects", "--json", str(path)]) == 0
    rows = json.loads(path.read_text())
    assert len(rows) == 170 and {r["split"] for r in rows} == {"seen", "unseen", "novel"}
    assert "170 objects" in capsys.readouterr().out


def test_validate_command_on_a_stored_clamp(tmp_path, capsys):
    grasps = palm_clamp(n=2)
    grasps.object_id = "box/000"
    f = tmp_path / "clamp.npz"
    grasps.save(f)
    out = tmp_path / "v.json"
    # the clamp was built for the fixture box, not box/000: the verdicts come from physics
    assert main(["validate", str(f), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["object"] == "box/000" and report["n_candidates"] == 2
    assert len(report["grasps"]) == 2 and "directions" in report["grasps"][0]


def test_validate_bad_inputs_are_clear(tmp_path):
    with pytest.raises(SystemExit, match="does not exist"):
        main(["validate", str(tmp_path / "missing.npz"), "--object", "box/000"])
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"junk")
    with pytest.raises(SystemExit, match="not a readable"):
        main(["validate", str(bad), "--object", "box/000"])
    f = tmp_path / "ok.npz"
    palm_clamp().save(f)
    with pytest.raises(SystemExit, match="pot/999"):
        main(["validate", str(f), "--object", "pot/999"])


def test_synth_writes_contract_json_and_grasp_file(tmp_path):
    js = tmp_path / "s.json"
    assert main(["synth", "--object", "box/003", "--method", "uni2bim", "--steps", "30",
                 "--batch", "4", "--out", str(tmp_path), "--json", str(js)]) == 0  # fmt: skip
    report = json.loads(js.read_text())
    for key in ("object", "method", "steps", "n_candidates", "n_success", "success_rate",
                "wall_s"):  # fmt: skip
        assert key in report
    assert report["n_candidates"] == 4 and report["method"] == "uni2bim"
    # the saved file feeds bidex validate
    assert main(["validate", report["grasps_file"], "--json", str(tmp_path / "v.json")]) == 0
    v = json.loads((tmp_path / "v.json").read_text())
    assert v["n_candidates"] == 4


def test_synth_on_a_user_mesh_file(tmp_path):
    mesh = trimesh.creation.annulus(r_min=0.05, r_max=0.1, height=0.08)
    path = tmp_path / "ring.obj"
    mesh.export(path)
    js = tmp_path / "s.json"
    assert main(["synth", "--object", str(path), "--extent", "0.35", "--steps", "10",
                 "--batch", "2", "--out", str(tmp_path), "--json", str(js)]) == 0  # fmt: skip
    assert json.loads(js.read_text())["object"].startswith("user/")


@pytest.mark.parametrize("argv, message", [
    (["--object", "pot/999"], "pot/999"),
    (["--object", "box/000", "--batch", "0"], "batch"),
    (["--object", "box/000", "--method", "magic"], "unknown method"),
    (["--object", "box/000", "--method", "ours", "--checkpoint", "{garbage}"], "garbage.pt"),
    (["--object", "box/000", "--method", "ours-joint", "--checkpoint", "{missing}"],
     "no affordance checkpoint"),
    (["--object", "box/000", "--method", "oracle", "--data", "{tmp}"], "has none for box/000"),
    (["--object", "box/000", "--method", "oracle", "--checkpoint", "{missing}"],
     "does not apply"),
])  # fmt: skip
def test_synth_bad_input(argv, message, tmp_path):
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    argv = [a.format(garbage=tmp_path / "garbage.pt", missing=tmp_path / "none.pt", tmp=tmp_path)
            for a in argv]  # fmt: skip
    with pytest.raises(SystemExit, match=message):
        main(["synth", *argv, "--steps", "1", "--out", str(tmp_path)])


def _start_positions(grasps_file: str) -> np.ndarray:
    """Wrist positions [B, 2, 3] of a --steps 0 synth run: its starts, unrefined."""
    from bidex_common.grasp import BimanualGrasp

    grasps, _, _ = BimanualGrasp.load(grasps_file)
    return np.asarray(grasps.wrist_pos, dtype=float)


def _expected_starts(method_name: str, keypoints: np.ndarray, seed: int = 0) -> np.ndarray:
    from bidex.paths import ROOT
    from bidex_affordance.defaults import GRASP_PRIOR
    from bidex_common.objects import load_object
    from bidex_refine.grasp_prior import GraspPrior
    from bidex_refine.initializations import keypoint_init
    from bidex_refine.methods import get_method

    method = get_method(method_name)
    prior = GraspPrior.load(ROOT / GRASP_PRIOR)
    return keypoint_init(load_object("box/000"), keypoints, seed, method.init_config, prior)[0]


@pytest.mark.parametrize("method", ["ours", "oracle"])
def test_synth_of_a_keypoint_method_starts_from_its_own_keypoints(method, tmp_path):
    """Without --keypoints: ours from the shipped model's pairs, the oracle from box/000's
    committed dataset labels; the starts are keypoint_init of exactly those keypoints."""
    from bidex.affordance_cmds import method_keypoints
    from bidex_common.objects import load_object
    from bidex_refine.methods import get_method

    js = tmp_path / "s.json"
    assert main(["synth", "--object", "box/000", "--method", method, "--steps", "0",
                 "--batch", "3", "--threads", "1", "--out", str(tmp_path),
                 "--json", str(js)]) == 0  # fmt: skip
    out = json.loads(js.read_text())
    assert out["n_candidates"] == 3
    keypoints = method_keypoints(get_method(method), load_object("box/000"), 3, 0)
    started = _start_positions(out["grasps_file"])
    np.testing.assert_allclose(started, _expected_starts(method, keypoints), atol=1e-5)
    # and not any keypoints: the pairs of another seed start elsewhere
    other = method_keypoints(get_method(method), load_object("box/000"), 3, 1)
    assert not np.allclose(started, _expected_starts(method, other), atol=1e-3)


def test_synth_with_hand_picked_keypoints(tmp_path):
    kp = np.array([[[0.14, 0.0, 0.0], [-0.14, 0.0, 0.0]]] * 3)
    path = tmp_path / "kp.npy"
    np.save(path, kp)
    js = tmp_path / "s.json"
    assert main(["synth", "--object", "box/000", "--method", "oracle", "--keypoints", str(path),
                 "--steps", "0", "--batch", "3", "--out", str(tmp_path),
                 "--json", str(js)]) == 0  # fmt: skip
    out = json.loads(js.read_text())
    assert out["n_candidates"] == 3
    started = _start_positions(out["grasps_file"])
    np.testing.assert_allclose(started, _expected_starts("oracle", kp), atol=1e-5)
    # the right hand starts on the +x keypoint's side, the left on the -x side
    assert (started[:, 0, 0] > 0).all() and (started[:, 1, 0] < 0).all()
    # the given keypoints, not the labels': the labels' pairs start elsewhere
    assert main(["synth", "--object", "box/000", "--method", "oracle", "--steps", "0",
                 "--batch", "3", "--out", str(tmp_path), "--json", str(js)]) == 0  # fmt: skip
    assert not np.allclose(_start_positions(json.loads(js.read_text())["grasps_file"]),
                           started, atol=1e-3)  # fmt: skip


def test_demo_quick_writes_report_and_picture(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--offline", "--quick", "--out", str(out)]) == 0  # no ROS graph
    report = json.loads((out / "demo.json").read_text())
    assert "success" in report and "reason" in report
    png = out / "demo.png"
    assert png.exists() and png.stat().st_size > 10_000
