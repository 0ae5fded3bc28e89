"""bidex eval table1 / steps / table3 end to end (--quick) on a tiny hand-labelled dataset."""

import json

import pytest

from bidex.cli import main
from bidex_affordance.datagen import DatagenConfig, write_shard
from bidex_common.objects import load_object
from bidex_sim_bridge.fixtures import palm_clamp


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    for oid in ("box/000", "box/010"):
        asset = load_object(oid)
        write_shard(root, asset, DatagenConfig(steps=0, candidates=2),
                    palm_clamp(n=2, size=tuple(asset.mesh.extents)), 2, {"success": 2}, 0.0)
    return root


def _args(data, results, *extra):
    return ["--quick", "--data", str(data), "--results", str(results), "--threads", "1",
            "--checkpoint", str(results / "none.pt"), *extra]  # fmt: skip


def test_table3_then_table1_and_steps_share_records(tiny_dataset, tmp_path):
    assert main(["eval", "table3", *_args(tiny_dataset, tmp_path, "--objects", "box/010")]) == 0
    t3 = json.loads((tmp_path / "table3.json").read_text())
    by_method = {r["method"]: r for r in t3["rows"]}
    assert set(by_method) == {"bimangrasp", "ours", "ours-ray", "oracle", "oracle-ray"}
    records = json.loads((tmp_path / "eval_records.json").read_text())["records"]
    for method, row in by_method.items():
        # the table is a view of the stored records: the row pools exactly the method's record
        (record,) = [r for r in records if r["method"] == method and r["steps"] == row["steps"]]
        assert row["unseen"]["n"] == record["n"] == 2
        assert row["unseen"]["n_success"] == record["n_success"]
    modes = t3["failure_modes_ours"]
    n_failed = 2 - by_method["ours"]["unseen"]["n_success"]
    assert sum(modes.values()) == n_failed  # every failure gets exactly one mode
    assert (tmp_path / "table3.md").read_text().count("|") > 10

    # steps needs the same budgets of bimangrasp and ours on box/010 (--quick): it reuses
    # table3's records as they are and runs nothing
    assert main(["eval", "steps", *_args(tiny_dataset, tmp_path, "--objects", "box/010")]) == 0
    steps = json.loads((tmp_path / "steps.json").read_text())
    assert {(r["method"], r["steps"]) for r in steps["rows"]} == {
        ("ours", 5), ("ours", 10), ("bimangrasp", 5), ("bimangrasp", 20)}
    assert (tmp_path / "steps.png").stat().st_size > 5000
    assert json.loads((tmp_path / "eval_records.json").read_text())["records"] == records

    assert main(["eval", "table1", *_args(tiny_dataset, tmp_path, "--objects", "box/000",
                                          "box/010", "--methods", "bimangrasp,ours")]) == 0
    t1 = json.loads((tmp_path / "table1.json").read_text())
    ours = next(r for r in t1["rows"] if r["method"] == "ours")
    assert ours["groups"]["seen"]["n"] == 2 and ours["groups"]["unseen"]["n"] == 2
    assert ours["groups"].get("lamp") is None


def test_unknown_method_and_object_are_clear_errors(tiny_dataset, tmp_path):
    with pytest.raises(KeyError, match="unknown method"):
        main(["eval", "table1", *_args(tiny_dataset, tmp_path, "--methods", "nope")])
    with pytest.raises(SystemExit, match="unknown object"):
        main(["eval", "table1", *_args(tiny_dataset, tmp_path, "--objects", "nope/1")])


def test_editing_a_method_config_invalidates_its_records(tiny_dataset, tmp_path, monkeypatch):
    from dataclasses import replace

    import bidex_refine.methods as methods
    from bidex_refine.initializations import InitConfig

    args = _args(tiny_dataset, tmp_path, "--objects", "box/010", "--methods", "bimangrasp,ours")
    store = tmp_path / "eval_records.json"
    assert main(["eval", "table1", *args]) == 0
    before = json.loads(store.read_text())["records"]
    stamp = {m: {r["method_config"] for r in before if r["method"] == m}
             for m in ("bimangrasp", "ours")}  # fmt: skip
    assert stamp["ours"] == {methods.method_fingerprint(methods.get_method("ours"))}

    edited = replace(methods.METHODS["ours"], init_config=InitConfig(normal_weight=0.3))
    monkeypatch.setitem(methods.METHODS, "ours", edited)
    assert methods.method_fingerprint(edited) not in stamp["ours"]
    assert main(["eval", "table1", *args]) == 0
    after = json.loads(store.read_text())["records"]
    # ours ran again under its new config; bimangrasp's records were reused as they were
    assert {r["method_config"] for r in after if r["method"] == "ours"} == {
        methods.method_fingerprint(edited)}
    assert ([r for r in after if r["method"] == "bimangrasp"]
            == [r for r in before if r["method"] == "bimangrasp"])  # fmt: skip
    # a changed description is not a changed method
    assert methods.method_fingerprint(replace(edited, description="x")) == \
        methods.method_fingerprint(edited)


def test_no_run_tabulates_only_what_is_stored(tiny_dataset, tmp_path, capsys):
    store, table = tmp_path / "eval_records.json", tmp_path / "table1.json"
    args = _args(tiny_dataset, tmp_path, "--methods", "bimangrasp")
    assert main(["eval", "table1", *args, "--objects", "box/010"]) == 0
    before, table_before = json.loads(store.read_text())["records"], table.read_text()
    row = next(r for r in json.loads(table_before)["rows"] if r["method"] == "bimangrasp")
    assert row["groups"]["unseen"]["n"] == 2 and row["groups"]["seen"] is None
    capsys.readouterr()
    assert main(["eval", "table1", *args, "--objects", "box/010", "box/000", "--no-run"]) == 0
    assert json.loads(store.read_text())["records"] == before  # nothing ran
    out = capsys.readouterr().out
    assert "bimangrasp: --no-run: 1 objects lack" in out and "box/000" in out
    assert "CPU-min left at the mean of 1 stored runs" in out  # box/010's run prices box/000's
    # the partial tabulation is printed; the complete table on disk is not replaced by it
    assert "left as they were" in out and table.read_text() == table_before
    table.unlink()
    assert main(["eval", "table1", *args, "--objects", "box/010", "--no-run"]) == 0
    # nothing missing: written, from the stored records alone
    assert json.loads(table.read_text())["rows"] == json.loads(table_before)["rows"]


def test_failure_modes_of_ours_do_not_depend_on_the_table_that_ran_it(tiny_dataset, tmp_path):
    """The wrong-region test needs the labels whether or not the run includes oracle."""

    def ours_modes(results):
        records = json.loads((results / "eval_records.json").read_text())["records"]
        return {r["steps"]: r["failure_modes"] for r in records if r["method"] == "ours"}

    alone, with_oracle = tmp_path / "alone", tmp_path / "with_oracle"
    assert main(["eval", "table1", *_args(tiny_dataset, alone, "--objects", "box/010",
                                          "--methods", "ours")]) == 0  # fmt: skip
    assert main(["eval", "table3", *_args(tiny_dataset, with_oracle, "--objects",
                                          "box/010")]) == 0  # fmt: skip
    modes = ours_modes(alone)
    assert modes == ours_modes(with_oracle)
    assert sum(m["wrong_region"] for m in modes.values()) > 0  # untrained keypoints land far


def test_a_sampling_temperature_reaches_the_starts_and_tags_its_records(
        tiny_dataset, tmp_path, monkeypatch):  # fmt: skip
    import bidex_affordance.evaluation as evaluation

    used = []
    real = evaluation.model_keypoint_pairs

    def spy(model, points, normals, n, selection, temperature, seed):
        used.append(temperature)
        return real(model, points, normals, n, selection, temperature, seed)

    monkeypatch.setattr(evaluation, "model_keypoint_pairs", spy)
    store = tmp_path / "eval_records.json"
    args = _args(tiny_dataset, tmp_path, "--objects", "box/010", "--methods", "ours")
    assert main(["eval", "table1", *args]) == 0
    assert main(["eval", "table1", *args, "--temperature", "2"]) == 0
    assert used == [evaluation.InitSources.temperature, 2.0]
    sources = {r["source"] for r in json.loads(store.read_text())["records"]}
    # they replaced the default's (one store, one config); ours also names the grasp prior
    assert len(sources) == 1 and sources.pop().startswith("untrained@T2.0+grasp_prior.npz:")
    assert main(["eval", "table1", *args, "--temperature", "2"]) == 0
    assert len(used) == 2  # its records exist: nothing ran again
    assert main(["eval", "table1", *args]) == 0  # not taken for the default's records
    assert len(used) == 3
    with pytest.raises(SystemExit, match="--temperature must be positive"):
        main(["eval", "table1", *args, "--temperature", "0"])
    with pytest.raises(SystemExit, match="--temperature must be positive"):
        main(["eval", "table1", *args, "--temperature", "inf"])


def test_a_change_to_the_record_code_or_protocol_invalidates_records(
        tiny_dataset, tmp_path, monkeypatch, capsys):  # fmt: skip
    import bidex.eval_cmds as eval_cmds

    code = tmp_path / "energy_stand_in.py"  # one more file of the record code, edited below
    code.write_text("WEIGHT = 1.0\n")
    files = (*eval_cmds.record_code(), str(code))
    monkeypatch.setattr(eval_cmds, "record_code", lambda: files)
    store, table = tmp_path / "eval_records.json", tmp_path / "table1.json"
    args = _args(tiny_dataset, tmp_path, "--objects", "box/010", "--methods", "bimangrasp")

    def fingerprints() -> set[str]:
        return {r["fingerprint"] for r in json.loads(store.read_text())["records"]}

    assert main(["eval", "table1", *args]) == 0
    first = fingerprints()
    assert len(first) == 1
    assert main(["eval", "table1", *args, "--no-run"]) == 0  # unchanged: the records count
    assert json.loads(table.read_text())["skipped"] == {}

    # the object decomposed again (other collision parts, same code): its records are stale
    stored = json.loads(store.read_text())
    assert {r["parts"] for r in stored["records"]} == {load_object("box/010").parts_hash}
    store.write_text(json.dumps({**stored, "records": [dict(r, parts="0" * 16)
                                                       for r in stored["records"]]}))
    capsys.readouterr()
    assert main(["eval", "table1", *args, "--no-run"]) == 0
    assert "bimangrasp: --no-run: 1 objects lack" in capsys.readouterr().out
    store.write_text(json.dumps(stored))

    code.write_text("WEIGHT = 2.0\n")
    capsys.readouterr()
    assert main(["eval", "table1", *args, "--no-run"]) == 0
    assert "bimangrasp: --no-run: 1 objects lack" in capsys.readouterr().out  # stale
    assert json.loads(table.read_text())["skipped"] == {}  # the last full table stays
    assert main(["eval", "table1", *args]) == 0  # runs them again
    second = fingerprints()
    assert len(second) == 1 and second != first

    monkeypatch.setattr(eval_cmds, "protocol_version", lambda: "protocol-under-test")
    capsys.readouterr()
    assert main(["eval", "table1", *args, "--no-run"]) == 0
    assert "bimangrasp: --no-run: 1 objects lack" in capsys.readouterr().out


def test_the_fingerprint_covers_checkpoint_and_labels():
    from bidex.eval_cmds import record_fingerprint

    base = record_fingerprint("code", "1", "ckpt-a", "manifest-a")
    assert base == record_fingerprint("code", "1", "ckpt-a", "manifest-a")
    assert len({base, record_fingerprint("code", "1", "ckpt-b", "manifest-a"),
                record_fingerprint("code", "1", "ckpt-a", "manifest-b"),
                record_fingerprint("code", "2", "ckpt-a", "manifest-a"),
                record_fingerprint("code2", "1", "ckpt-a", "manifest-a")}) == 5


def test_tables_and_the_record_store_carry_provenance(tiny_dataset, tmp_path):
    args = _args(tiny_dataset, tmp_path, "--objects", "box/010", "--methods", "bimangrasp")
    assert main(["eval", "table1", *args]) == 0
    for name in ("table1.json", "eval_records.json"):
        block = json.loads((tmp_path / name).read_text())["provenance"]
        assert block["command"].startswith("bidex ")
        assert set(block) >= {"commit", "dirty", "checkpoints", "data_manifest_sha256",
                              "protocol_version", "created"}  # fmt: skip


def test_labels_made_on_another_cloud_are_not_used(tiny_dataset, tmp_path, capsys):
    import shutil

    import numpy as np

    from bidex.eval_cmds import labels_on_another_cloud
    from bidex_affordance.datagen import shard_path

    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    assert labels_on_another_cloud(data, ["box/000", "box/010"]) == []
    path = shard_path(data, "box/010")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(str(arrays["header"]))
    arrays["header"] = np.array(json.dumps({**header, "points_hash": "0" * 16}))
    np.savez(path, **arrays)
    assert labels_on_another_cloud(data, ["box/000", "box/010"]) == ["box/010"]
    # the oracle then has no labels for box/010: it is skipped with the reason, not run off them
    args = ["--quick", "--data", str(data), "--results", str(tmp_path), "--threads", "1",
            "--objects", "box/010", "--methods", "oracle"]  # fmt: skip
    assert main(["eval", "table3", *args]) == 0
    out, err = capsys.readouterr()
    assert "box/010 were made on another sampling" in err
    assert "oracle: box/010: no labels" in out + err
    store = tmp_path / "eval_records.json"
    assert not store.exists() or not json.loads(store.read_text())["records"]


def test_wilson_interval_and_the_ratio_bootstrap():
    from bidex.eval_cmds import _pooled, _ratio_interval, wilson_interval

    lo, hi = wilson_interval(21, 110)
    assert lo == pytest.approx(0.1283, abs=1e-3) and hi == pytest.approx(0.2747, abs=1e-3)
    assert wilson_interval(0, 20)[0] == 0.0 and 0.1 < wilson_interval(0, 20)[1] < 0.2
    # a method twice as good on every one of 8 objects: the interval sits around 2
    records = []
    for i in range(8):
        for method, k in (("a", 4 + i % 3), ("b", 2 + i % 3 - (i % 3) // 2)):
            records.append({"method": method, "steps": 1000, "object": f"o/{i}", "n": 16,
                            "n_success": k, "cpu_s": 10.0})  # fmt: skip
    objs = {f"o/{i}" for i in range(8)}
    a, b = (_pooled(records, m, 1000, objs) for m in ("a", "b"))
    assert a["n"] == b["n"] == 128 and a["rate"] > b["rate"]
    lo, hi = _ratio_interval(a, b, "rate")
    assert lo < a["n_success"] / b["n_success"] < hi and lo > 1.5
    assert _pooled(records, "c", 1000, objs) is None


def test_the_real_set_is_drawn_by_split_and_its_ids_are_known():
    import argparse

    from bidex.eval_cmds import _groups, _objects
    from bidex_common.objects import list_objects

    args = argparse.Namespace(objects=None, splits="unseen,novel", per_category=1, quick=False,
                              set="real")  # fmt: skip
    chosen = _objects(args)
    real = {i.id: i for i in list_objects(None, object_set="real")}
    assert chosen and all(oid in real and real[oid].split == split for oid, split in chosen)
    novel_categories = {real[o].category for o, s in chosen if s == "novel"}
    assert len(novel_categories) >= 2
    explicit = argparse.Namespace(objects=[chosen[0][0], "box/010"], set="library")
    assert _objects(explicit) == [chosen[0], ("box/010", "unseen")]
    records = [{"split": "novel", "category": c} for c in novel_categories]
    assert set(_groups(records)) == {"seen", "unseen", *novel_categories}
    library = [{"split": "novel", "category": c} for c in ("basket", "lamp")]
    assert _groups(library) == ("seen", "unseen", "lamp", "basket")
