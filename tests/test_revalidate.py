"""Re-judging a stored dataset under the current validation protocol."""

import json
import shutil
from pathlib import Path

import numpy as np

from bidex.cli import main
from bidex_affordance.revalidate import revalidate_dataset, shard_protocol
from bidex_sim_bridge.validator import PROTOCOL_VERSION

ROOT = Path(__file__).resolve().parents[1]
SHARD = ROOT / "data" / "affordance" / "shards" / "box_000.npz"


def _small_v1_dataset(tmp_path: Path, n: int = 5) -> tuple[Path, int]:
    """A copy of box/000's shard cut to ``n`` grasps, marked as judged under protocol 1,
    with grasp 0 turned into one whose index and middle fingers overlap by ~16 mm."""
    with np.load(SHARD, allow_pickle=False) as d:
        arrays = {k: d[k] for k in d.files}
    header = json.loads(str(arrays.pop("header")))
    header.pop("protocol_version", None)
    header.pop("revalidated", None)
    for k in [k for k in arrays if k.startswith("grasp_") or k == "keypoints"]:
        arrays[k] = arrays[k][:n].copy()
    arrays["grasp_joints"][0, :, 0] = 0.349  # FFJ3 into the middle finger
    arrays["grasp_joints"][0, :, 4] = -0.349  # MFJ3 into the index finger
    header["n_valid"] = n
    header["points_hash"] = "0" * 16  # as if labelled on a cloud sampled by other packages
    data = tmp_path / "ds"
    (data / "shards").mkdir(parents=True)
    np.savez_compressed(data / "shards" / SHARD.name, header=np.array(json.dumps(header)),
                        **arrays)
    manifest = json.loads((ROOT / "data" / "affordance" / "manifest.json").read_text())
    manifest["shards"] = [r for r in manifest["shards"] if r["object_id"] == "box/000"]
    (data / "manifest.json").write_text(json.dumps(manifest))
    return data, n


def test_revalidation_drops_overlapping_fingers_and_records_why(tmp_path):
    data, n = _small_v1_dataset(tmp_path)
    records = revalidate_dataset(data, workers=1, progress=False)
    (rec,) = records
    assert rec["from_protocol"] == "1" and rec["protocol_version"] == PROTOCOL_VERSION
    assert rec["n_before"] == n and rec["n_after"] < n
    assert sum(rec["reasons"].values()) == n - rec["n_after"]
    with np.load(data / "shards" / SHARD.name, allow_pickle=False) as d:
        header = json.loads(str(d["header"]))
        assert len(d["keypoints"]) == len(d["grasp_joints"]) == rec["n_after"]
        # the overlapping grasp is gone: no stored grasp keeps FFJ3 = MFJ3 = +-0.349
        assert not np.any((d["grasp_joints"][:, :, 0] == 0.349)
                          & (d["grasp_joints"][:, :, 4] == -0.349))
    assert shard_protocol(header) == PROTOCOL_VERSION
    assert header["revalidated"]["n_before"] == n
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["protocol_versions"] == {PROTOCOL_VERSION: 1}
    # the survivors are labelled again on today's cloud: the shard's labels load again
    from bidex_affordance.datagen import shard_labels
    from bidex_common.objects import load_object

    labels, _ = shard_labels(data, load_object("box/000"))
    assert len(labels.keypoints) == rec["n_after"]
    assert manifest["shards"][0]["n_valid"] == rec["n_after"]
    # a second run resumes: nothing is simulated again, the record says what the first did
    again = revalidate_dataset(data, workers=1, progress=False)
    assert again[0]["skipped"] and again[0]["n_after"] == rec["n_after"]
    assert again[0]["n_before"] == n


def test_validate_dataset_command_writes_the_summary(tmp_path, capsys):
    data, n = _small_v1_dataset(tmp_path, n=3)
    out = tmp_path / "reval.json"
    assert main(["validate", "--dataset", str(data), "--workers", "1", "--json", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["grasps_before"] == n
    assert summary["grasps_after"] == summary["objects"][0]["n_after"] < n
    assert sum(summary["failure_reasons"].values()) == n - summary["grasps_after"]


def test_datagen_refuses_to_extend_a_shard_of_an_older_protocol(tmp_path):
    import pytest

    from bidex_affordance.datagen import DatagenConfig, _resume_point
    from bidex_common.objects import load_object

    data, _ = _small_v1_dataset(tmp_path, n=2)
    with np.load(data / "shards" / SHARD.name, allow_pickle=False) as d:
        header = json.loads(str(d["header"]))
    config = DatagenConfig(**{k: v for k, v in header["config"].items() if k != "labels"})
    with pytest.raises(ValueError, match="bidex validate --dataset"):
        _resume_point(data, load_object("box/000"), config)
    shutil.rmtree(data)
