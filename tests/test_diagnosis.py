"""``bidex diagnose``: per-candidate start and refinement state, and what blocks validity."""

import json

import numpy as np
import pytest
import torch

from bidex.cli import main
from bidex_affordance.diagnosis import (
    DiagnosisConfig,
    blocking_term,
    diagnose_object,
    filter_failures,
    palm_centres,
    summarize,
)
from bidex_affordance.evaluation import InitSources, load_label_pairs
from bidex_affordance.inference import label_keypoint_pairs
from bidex_affordance.synthesis import EnergyFilter
from bidex_common.objects import load_object
from bidex_refine.hand_pair import HandPair
from bidex_refine.methods import get_method

OBJECT = "box/000"  # a library object with labelled grasps in data/affordance
CONFIG = DiagnosisConfig(candidates=2, steps=(2, 5), seed=3)
ROW_KEYS = {"method", "object", "category", "steps", "candidate", "palm_sdf_m",
            "contact_sdf_m", "contact_abs_mean_m", "terms", "energy", "dominant_term",
            "filter_passed", "filter_failure", "valid", "reason", "blocking", "start"}  # fmt: skip


@pytest.fixture(scope="module")
def asset():
    return load_object(OBJECT)


@pytest.fixture(scope="module")
def sources():
    labels = load_label_pairs("data/affordance", [OBJECT])
    assert OBJECT in labels, f"the committed dataset lost the labels of {OBJECT}"
    return InitSources(labels=labels)


@pytest.fixture(scope="module")
def oracle_ray(asset, sources):
    return diagnose_object("oracle-ray", asset, sources, CONFIG)


def test_rows_cover_the_start_and_every_budget_with_consistent_verdicts(asset, sources):
    diagnosis = diagnose_object("bimangrasp", asset, sources, CONFIG)
    rows = diagnosis.rows
    assert [(r["steps"], r["candidate"]) for r in rows] == [
        (k, b) for k in (0, 2, 5) for b in range(2)]
    assert set(diagnosis.poses) == {0, 2, 5} and diagnosis.poses[5].shape == (2, 2, 31)
    for r in rows:
        assert set(r) == ROW_KEYS
        assert len(r["palm_sdf_m"]) == 2 and np.shape(r["contact_sdf_m"]) == (2, 4)
        assert {"dis", "pen", "spen", "joints", "fc", "hand_hand"} <= set(r["terms"])
        assert r["dominant_term"] in r["terms"]
        # e_dis is the sum of the active contacts' |SDF|: the recorded distances are those
        assert r["terms"]["dis"] == pytest.approx(np.abs(r["contact_sdf_m"]).sum(), abs=2e-3)
        assert r["filter_passed"] == (r["filter_failure"] is None)
        assert r["valid"] == (r["blocking"] is None) == (r["reason"] == "")
        if not r["filter_passed"]:
            assert r["reason"] == "energy_filter"
            assert r["blocking"] == f"filter:{r['filter_failure']}"
        assert r["start"] == rows[r["candidate"]]["start"]  # the start, repeated on every row
    json.dumps(rows)  # plain JSON
    # the random start: palms a few centimetres beyond the inflated hull, no keypoint angles
    assert set(rows[0]["start"]) == {"palm_sdf_m"}
    assert all(d > 0 for r in rows if r["steps"] == 0 for d in r["palm_sdf_m"])


def test_the_ray_start_puts_the_palm_centre_five_cm_out_along_the_ray(asset, sources, oracle_ray):
    offset = get_method("oracle-ray").init_config.keypoint_offset
    pairs = label_keypoint_pairs(asset.points, sources.labels[OBJECT], CONFIG.candidates,
                                 CONFIG.seed)  # the keypoints the start was built from
    palm = palm_centres(HandPair(), torch.as_tensor(oracle_ray.poses[0]))
    np.testing.assert_allclose(np.linalg.norm(palm - pairs.keypoints, axis=-1), offset,
                               atol=1e-5)  # fmt: skip
    starts = [r for r in oracle_ray.rows if r["steps"] == 0]
    half = np.abs(asset.mesh.vertices).max(0)  # box/000 is axis-aligned at the origin
    for r in starts:
        # outside the object, no farther from it than from the keypoint on its surface
        assert all(0 < d <= offset + 2e-3 for d in r["palm_sdf_m"]), r["palm_sdf_m"]
        # the paper's start faces the ray exactly, so its angle to the normal is the ray's
        np.testing.assert_allclose(r["start"]["approach_vs_ray_deg"], 0.0, atol=0.05)
        np.testing.assert_allclose(r["start"]["approach_vs_normal_deg"],
                                   r["start"]["ray_vs_normal_deg"], atol=0.05)  # fmt: skip
        # over its keypoint's box face the palm is offset * cos(angle to the normal) off the
        # face's plane (beyond an edge its nearest box point is on the edge or on another
        # face, farther than that)
        expected = offset * np.cos(np.radians(r["start"]["approach_vs_normal_deg"]))
        out = np.abs(palm[r["candidate"]]) > half
        face = np.abs(np.abs(pairs.keypoints[r["candidate"]]) - half) < 1e-3
        same_face = (out.sum(-1) == 1) & (out == face).all(-1)
        assert np.all((np.asarray(r["palm_sdf_m"]) <= expected + 2e-3)[same_face])


def test_summary_counts_add_up(oracle_ray):
    summary = summarize(oracle_ray.rows)
    assert [(s["method"], s["steps"]) for s in summary] == [("oracle-ray", k) for k in (0, 2, 5)]
    for s in summary:
        assert s["n"] == 2 and s["n_valid"] + sum(s["blocking"].values()) == s["n"]
        assert sum(s["dominant_term"].values()) == s["n"]
        assert s["palm_sdf_m"] == sorted(s["palm_sdf_m"])
        facing = s["facing_starts"]
        assert facing["n"] + facing["n_other"] == s["n"]
        assert len(s["start_approach_vs_normal_deg"]) == 3
        dense = s["dense_starts"]
        assert dense["n"] + dense["n_other"] == s["n"]
        assert dense["n_valid"] + dense["n_other_valid"] == s["n_valid"]
    # label keypoints lie where the labels are: their density is positive, at most 1
    density = np.array([r["start"]["keypoint_label_density"] for r in oracle_ray.rows])
    assert (density > 0).all() and (density <= 1 + 1e-6).all()


def test_blocking_terms_and_filter_conditions():
    assert blocking_term("") is None
    assert blocking_term("slip:+z") == "slip" and blocking_term("invalid:joints") == "invalid"
    assert blocking_term("penetration") == "penetration"
    f = EnergyFilter(max_dis=0.08, max_pen=0.02)
    terms = {"dis": torch.tensor([[0.01, 0.01], [0.05, 0.05], [0.01, 0.0], [0.1, 0.0]]),
             "pen": torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.015, 0.01], [0.03, 0.0]])}
    assert filter_failures(terms, f) == [None, "dis", "pen", "dis+pen"]
    assert [c is None for c in filter_failures(terms, f)] == f.passes(terms).tolist()
    assert filter_failures(terms, EnergyFilter(enabled=False)) == [None] * 4


def test_cli_writes_rows_summary_and_provenance(tmp_path, capsys):
    out, png = tmp_path / "diagnosis.json", tmp_path / "diagnosis.png"
    assert main(["diagnose", "--methods", "bimangrasp,oracle-ray", "--objects", OBJECT,
                 "--candidates", "2", "--steps", "2,5", "--json", str(out),
                 "--png", str(png)]) == 0  # fmt: skip
    data = json.loads(out.read_text())
    assert data["methods"] == ["bimangrasp", "oracle-ray"] and data["steps"] == [0, 2, 5]
    assert len(data["rows"]) == 2 * 3 * 2 and len(data["summary"]) == 2 * 3
    block = data["provenance"]
    assert block["commit"] and "protocol_version" in block and block["data_manifest_sha256"]
    assert png.is_file() and data["plot"] == str(png)
    assert "oracle-ray" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="unknown methods"):
        main(["diagnose", "--methods", "nope", "--objects", OBJECT])


def test_failed_starts_are_rendered_beside_a_validated_grasp(tmp_path, asset, oracle_ray):
    import copy

    from bidex.diagnose_cmds import _render_starts

    run = copy.deepcopy(oracle_ray)
    final = max(run.poses)
    verdicts = {0: (False, "penetration", "penetration"), 1: (True, None, "")}
    for r in run.rows:
        if r["steps"] == final:  # one failed and one validated candidate at the last budget
            r["valid"], r["blocking"], r["reason"] = verdicts[r["candidate"]]
    png = tmp_path / "starts.png"
    picked = _render_starts([run], {OBJECT: asset}, final, str(png), "oracle-ray")
    assert png.is_file() and png.stat().st_size > 10_000
    assert [(p["candidate"], p["shown"]) for p in picked] == [
        (0, "start"), (1, f"valid after {final} steps")]
    # a run without a validated grasp has nothing to show beside its failures
    assert _render_starts([oracle_ray], {OBJECT: asset}, final, str(tmp_path / "no.png")) == []
