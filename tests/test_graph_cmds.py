"""``bidex trials`` (the sim trial protocol, in-process through the nodes' library functions)
on a tiny budget: the JSON rows ``{method, trials, successes}``, paired poses, per-stage
reasons."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest

from bidex.cli import main
from bidex.graph_cmds import TrialConfig, trial_pose


@pytest.fixture(scope="module")
def untrained_checkpoint(tmp_path_factory):
    import torch

    from bidex_affordance.checkpoint import save_checkpoint
    from bidex_affordance.model import AffordanceConfig, AffordanceNet

    torch.manual_seed(0)
    model = AffordanceNet(AffordanceConfig(
        sa_npoints=(64, 16), sa_mlps=((16, 16, 32), (32, 32, 64)), global_mlp=(64, 128),
        fp_mlps=((64,), (64,), (32,)), feature_dim=32, head_hidden=32))  # fmt: skip
    path = tmp_path_factory.mktemp("trials") / "untrained.pt"
    save_checkpoint(path, model)
    return path


def test_trials_write_rows_per_method_with_stage_reasons(tmp_path, untrained_checkpoint):
    out = tmp_path / "trials.json"
    assert main(["trials", "--objects", "box/000", "--trials", "1", "--methods",
                 "ours,bimangrasp", "--steps", "5", "--candidates", "2", "--checkpoint",
                 str(untrained_checkpoint), "--json", str(out)]) == 0  # fmt: skip
    d = json.loads(out.read_text())
    assert d["pipeline"].startswith("in-process")
    assert d["affordance_model"] == "loaded"
    assert [r["method"] for r in d["rows"]] == ["ours", "bimangrasp"]
    for row in d["rows"]:
        mine = [r for r in d["trials"] if r["method"] == row["method"]]
        assert row["trials"] == len(mine) == 1
        assert row["successes"] == sum(bool(r["success"]) for r in mine)
        # five optimiser steps from an untrained model's (or a random) start cannot lift a box
        assert row["successes"] == 0
        assert sum(row["failures_by_stage"].values()) == 1
    recs = {r["method"]: r for r in d["trials"]}
    assert recs["ours"]["xy"] == recs["bimangrasp"]["xy"]  # paired: the same pose
    assert recs["ours"]["yaw"] == recs["bimangrasp"]["yaw"]
    assert "affordance" in recs["ours"]["timings"]  # the model ran on the sensed cloud
    assert "affordance" not in recs["bimangrasp"]["timings"]
    for r in d["trials"]:
        assert "perception" in r["timings"]
        if not r["success"]:
            assert r["reason"].startswith(r["stage"].split(":")[0]), r
    assert d["config"]["depth_noise_std_m"] > 0 and d["config"]["extrinsic_error_deg"] > 0


def test_ours_without_a_checkpoint_is_not_run_and_says_why(tmp_path):
    out = tmp_path / "t.json"
    assert main(["trials", "--objects", "box/000", "--trials", "1", "--methods", "ours",
                 "--steps", "1", "--candidates", "1", "--checkpoint",
                 str(tmp_path / "missing.pt"), "--json", str(out)]) == 0  # fmt: skip
    d = json.loads(out.read_text())
    (row,) = d["rows"]
    assert (row["method"], row["trials"], row["successes"]) == ("ours", 0, 0)
    assert "no trained affordance checkpoint" in row["not_run"]
    assert d["trials"] == []


@pytest.mark.parametrize("argv, words", [
    (["--objects", "pot/999"], "pot/999"),
    (["--methods", "ddpm"], "not served"),
    (["--trials", "0"], "--trials >= 1"),
])  # fmt: skip
def test_bad_trial_arguments_exit_with_a_reason(argv, words, tmp_path):
    with pytest.raises(SystemExit, match=words):
        main(["trials", *argv, "--json", str(tmp_path / "x.json")])


def test_trial_poses_are_seeded_and_on_the_table():
    from bidex_common.objects import load_object

    asset = load_object("box/000")
    cfg = TrialConfig()
    a, b = trial_pose(asset, cfg, 0, 3), trial_pose(asset, cfg, 0, 3)
    assert a[1] == b[1] and a[2] == b[2]
    assert trial_pose(asset, cfg, 0, 4)[1] != a[1]
    assert all(abs(v - c) <= cfg.xy_halfwidth for v, c in zip(a[1], cfg.xy_center, strict=True))


def test_worker_pool_gives_the_serial_records_in_the_serial_order():
    from bidex.graph_cmds import run_trials

    cfg = TrialConfig(objects=("box/000",), trials=2, methods=("bimangrasp",), steps=5,
                      n_candidates=2, torch_threads=1)  # fmt: skip
    keys = ("object", "trial", "method", "success", "stage", "xy", "yaw")
    serial = run_trials(cfg, log=None)
    pooled = run_trials(TrialConfig(**{**cfg.__dict__, "workers": 2}), log=None)
    assert [[r[k] for k in keys] for r in pooled["trials"]] == [
        [r[k] for k in keys] for r in serial["trials"]]  # fmt: skip
    assert [r["trial"] for r in pooled["trials"]] == [0, 1]
    assert pooled["config"]["workers"] == 2 and pooled["rows"] == serial["rows"]


def test_runs_over_disjoint_trials_merge_into_one_protocol(tmp_path):
    a, b, merged = (tmp_path / f"{n}.json" for n in ("a", "b", "merged"))
    common = ["trials", "--objects", "box/000", "--trials", "1", "--methods", "bimangrasp",
              "--steps", "2", "--candidates", "1"]  # fmt: skip
    assert main([*common, "--json", str(a)]) == 0
    assert main([*common, "--first-trial", "1", "--json", str(b)]) == 0
    assert main(["trials", "--merge", str(b), str(a), "--json", str(merged)]) == 0
    d = json.loads(merged.read_text())
    assert [t["trial"] for t in d["trials"]] == [0, 1]
    assert d["rows"][0]["trials"] == 2 and d["config"]["trials"] == 2
    assert d["trials"][1]["xy"] != d["trials"][0]["xy"]  # trial 1 is a new pose
    with pytest.raises(SystemExit, match="more than one run"):
        main(["trials", "--merge", str(a), str(a), "--json", str(tmp_path / "x.json")])
    other = tmp_path / "c.json"
    assert main([*common, "--first-trial", "2", "--seed", "7", "--json", str(other)]) == 0
    with pytest.raises(SystemExit, match="seed"):
        main(["trials", "--merge", str(a), str(other), "--json", str(tmp_path / "y.json")])


def test_runs_of_different_methods_merge_and_configs_must_agree(tmp_path):
    a, u, merged = (tmp_path / f"{n}.json" for n in ("a", "u", "merged"))
    common = ["trials", "--objects", "box/000", "--trials", "1", "--steps", "2",
              "--candidates", "1"]  # fmt: skip
    assert main([*common, "--methods", "bimangrasp", "--json", str(a)]) == 0
    assert main([*common, "--methods", "uni2bim,bimangrasp", "--json", str(u)]) == 0
    # bimangrasp from the first run, uni2bim from the second (its bimangrasp left out)
    assert main(["trials", "--merge", str(a), f"{u}:uni2bim", "--json", str(merged)]) == 0
    d = json.loads(merged.read_text())
    assert d["config"]["methods"] == ["bimangrasp", "uni2bim"]
    assert [(t["trial"], t["method"]) for t in d["trials"]] == [(0, "bimangrasp"),
                                                               (0, "uni2bim")]
    assert set(d["method_configs"]) == {"bimangrasp", "uni2bim"}
    with pytest.raises(SystemExit, match="more than one run"):
        main(["trials", "--merge", str(a), str(u), "--json", str(tmp_path / "x.json")])
    with pytest.raises(SystemExit, match="has no method"):
        main(["trials", "--merge", f"{a}:uni2bim", "--json", str(tmp_path / "x.json")])
    edited = json.loads(a.read_text())
    edited["method_configs"]["bimangrasp"] = "another"
    for t in edited["trials"]:
        t["trial"] += 5
    (tmp_path / "e.json").write_text(json.dumps(edited))
    with pytest.raises(SystemExit, match="different configurations"):
        main(["trials", "--merge", str(a), str(tmp_path / "e.json"), "--json",
              str(tmp_path / "y.json")])  # fmt: skip


def test_runs_of_a_keypoint_method_with_two_checkpoints_do_not_merge():
    from bidex.graph_cmds import merge_trial_results

    config = {**asdict(TrialConfig(objects=("box/000",), methods=("ours",), trials=1)),
              "objects": ["box/000"], "methods": ["ours"]}  # fmt: skip

    def run(trial: int, checkpoint_tag: str) -> dict:
        return {"pipeline": "in-process", "config": {**config, "first_trial": trial},
                "method_configs": {"ours": "fp"}, "model_sources": {"ours": checkpoint_tag},
                "affordance_model": "loaded", "wall_s": 1.0,
                "trials": [{"object": "box/000", "trial": trial, "method": "ours",
                            "success": False, "stage": "ik", "reason": "ik: none"}]}  # fmt: skip

    merged = merge_trial_results([run(0, "affordance.pt:aaa"), run(1, "affordance.pt:aaa")])
    assert merged["model_sources"] == {"ours": "affordance.pt:aaa"}
    with pytest.raises(ValueError, match="different checkpoints"):
        merge_trial_results([run(0, "affordance.pt:aaa"), run(1, "affordance.pt:bbb")])


def test_trial_rows_count_arm_failures_and_the_grasps_the_ik_filter_rejected():
    from bidex.trials import trial_rows

    records = [
        {"method": "ours", "success": True, "stage": "", "n_reachable": 4},
        {"method": "ours", "success": False, "stage": "ik"},  # all 16 rejected
        {"method": "ours", "success": False, "stage": "execute:pre-grasp", "n_reachable": 8},
        {"method": "ours", "success": False, "stage": "execute:lift", "n_reachable": 16},
        {"method": "ours", "success": False, "stage": "refine"},  # never reached the filter
    ]
    (row,) = trial_rows(records, ("ours",), n_candidates=16)
    assert row["successes"] == 1 and row["trials"] == 5
    assert row["arm_failures"] == 2  # ik and pre-grasp; lift and refine are not the arms'
    assert row["ik_rejected_share"] == round((12 + 16 + 8 + 0) / 64, 4)
    assert "ik_rejected_share" not in trial_rows(records, ("ours",))[0]


def test_execution_overrides_reach_the_trials_and_keep_runs_apart():
    from bidex.trials import execution_config, merge_trial_results

    tuned = TrialConfig(execution=(("palm_squeeze_m", 0.01),))
    assert execution_config(tuned).palm_squeeze_m == 0.01
    assert execution_config(tuned).squeeze_rad == tuned.squeeze_rad
    with pytest.raises(ValueError, match="unknown ExecutionConfig field"):
        execution_config(TrialConfig(execution=(("palm_squeez_m", 0.01),)))
    config = {**asdict(TrialConfig(objects=("box/000",), methods=("bimangrasp",), trials=1)),
              "objects": ["box/000"], "methods": ["bimangrasp"]}  # fmt: skip

    def run(trial: int, cfg: dict) -> dict:
        return {"pipeline": "in-process", "config": {**cfg, "first_trial": trial},
                "method_configs": {"bimangrasp": "fp"}, "model_sources": {},
                "affordance_model": "loaded", "wall_s": 1.0,
                "trials": [{"object": "box/000", "trial": trial, "method": "bimangrasp",
                            "success": False, "stage": "ik", "reason": "ik: none"}]}  # fmt: skip

    older = {k: v for k, v in config.items() if k != "execution"}  # written before the field
    merged = merge_trial_results([run(0, older), run(1, config)])
    assert [t["trial"] for t in merged["trials"]] == [0, 1]
    with pytest.raises(ValueError, match="execution"):
        merge_trial_results([run(0, config),
                             run(1, {**config, "execution": [["palm_squeeze_m", 0.01]]})])


def test_a_method_whose_model_files_are_missing_falls_back_and_says_why(tmp_path):
    from bidex.graph_bench import CHECKPOINT, choose_method

    missing = tmp_path / "missing"
    notes: list[str] = []
    assert choose_method("bimangrasp", missing, log=notes.append) == ("bimangrasp", "")
    assert choose_method("ours-reach", CHECKPOINT, log=None) == ("ours-reach", "")
    method, note = choose_method("ours-reach", missing, log=notes.append)
    assert method == "bimangrasp" and "no trained affordance checkpoint" in note
    method, note = choose_method("ours-reach", CHECKPOINT, log=None, reach_field=missing)
    assert method == "ours" and "no reachability field" in note
    method, note = choose_method("ours", CHECKPOINT, log=None, prior=missing)
    assert method == "ours-ray" and "no grasp prior" in note
    assert choose_method("ours-ray", CHECKPOINT, log=None, prior=missing) == ("ours-ray", "")
    assert len(notes) == 1 and notes[0].startswith("[graph] NOTE: ")
