"""Results files record where they came from (bidex.provenance, DESIGN.md §4)."""

import hashlib
import json
import subprocess
import sys

import numpy as np

from bidex.paths import ROOT
from bidex.provenance import (
    files_sha256,
    is_tracked,
    protocol_version,
    provenance,
    repo_relative,
    write_json,
    write_result,
)


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_provenance_names_commit_checkpoints_manifest_and_protocol(tmp_path):
    outside = tmp_path / "scratch.pt"
    outside.write_bytes(b"weights")
    manifest = tmp_path / "manifest.json"
    manifest.write_text('{"version": 3}')
    inside = ROOT / "pyproject.toml"  # any file of the checkout stands in for a shipped model

    def head() -> str:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()  # fmt: skip

    before = head()  # a commit may land meanwhile in a shared checkout
    block = provenance([inside, outside, tmp_path / "missing.pt", None], manifest,
                       command="bidex eval table2")  # fmt: skip
    assert block["command"] == "bidex eval table2"
    assert block["commit"] in (before, head()) and isinstance(block["dirty"], bool)
    # tracked by the repository: by its path in it; elsewhere (a scratch model): apart, as
    # given; both hashed
    assert block["checkpoints"] == {"pyproject.toml": _sha(inside)}
    assert block["untracked_checkpoints"] == {str(outside): _sha(outside)}
    assert block["data_manifest_sha256"] == _sha(manifest)
    assert block["protocol_version"] == protocol_version()
    assert block["created"].endswith("+00:00")


def test_the_protocol_version_is_the_validators():
    from bidex_sim_bridge import validator

    assert protocol_version() == str(getattr(validator, "PROTOCOL_VERSION", "1"))


def test_repo_relative_paths_and_what_git_tracks():
    assert repo_relative(ROOT / "models" / "affordance.pt") == "models/affordance.pt"
    assert repo_relative("/elsewhere/out/model.pt") == "/elsewhere/out/model.pt"
    assert is_tracked("pyproject.toml") and not is_tracked("out/never_committed.pt")
    assert not is_tracked("/elsewhere/out/model.pt")


def test_files_sha256_follows_content_and_names(tmp_path):
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 2\n")
    first = files_sha256([a, b])
    assert files_sha256([a, b]) == first
    a.write_text("x = 2\n")
    assert files_sha256([a, b]) != first
    edited = files_sha256([a, b])
    b.unlink()
    assert files_sha256([a, b]) != edited  # a deleted file changes it too


def test_write_json_is_atomic_and_takes_numpy(tmp_path):
    path = tmp_path / "deep" / "r.json"
    write_json(path, {"n": np.int64(3), "v": np.arange(2.0)})
    assert json.loads(path.read_text()) == {"n": 3, "v": [0.0, 1.0]}
    assert not list(path.parent.glob("*.tmp"))
    write_json(None, {"ignored": True})  # no path: nothing written, no error


def test_write_result_adds_command_and_provenance(tmp_path):
    path = tmp_path / "table.json"
    write_result(path, {"rows": [1]})
    data = json.loads(path.read_text())
    assert data["rows"] == [1]
    assert data["command"] == data["provenance"]["command"]
    assert data["provenance"]["commit"]


def test_bench_predict_writes_json_with_the_checkpoint(tmp_path):
    from bidex.affordance_cmds import DEFAULT_CHECKPOINT
    from bidex.cli import main

    out = tmp_path / "bench_predict.json"
    assert main(["bench", "predict", "--quick", "--threads", "1", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["median_ms"] > 0 and data["points"] == 8192
    expected = {"models/affordance.pt": _sha(DEFAULT_CHECKPOINT)} if is_tracked(
        "models/affordance.pt") else {}  # fmt: skip
    assert data["provenance"]["checkpoints"] == expected


def test_bench_checkpoints_per_benchmark():
    from bidex.bench import bench_checkpoints

    assert bench_checkpoints("validate") == [] and bench_checkpoints("synth") == []
    assert [repo_relative(p) for p in bench_checkpoints("predict")] == ["models/affordance.pt"]
    assert [repo_relative(p) for p in bench_checkpoints("graph")] == ["models/affordance.pt"]


def test_shared_defaults_load_without_torch():
    """The executor and the command line read the checkpoint paths and the sampling
    defaults without importing torch or the model."""
    code = ("import sys; import bidex_affordance.defaults as d; "
            "assert 'torch' not in sys.modules, 'torch imported'; "
            "print(d.AFFORDANCE_CHECKPOINT, d.DEFAULT_SELECTION, d.DEFAULT_TEMPERATURE)")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, check=True)  # fmt: skip
    assert done.stdout.split() == ["models/affordance.pt", "sample", "0.05"]
    from bidex_affordance import inference, model

    assert (inference.DEFAULT_SELECTION, inference.DEFAULT_TEMPERATURE,
            model.DEFAULT_TEMPERATURE) == ("sample", 0.05, 0.05)  # fmt: skip


def test_a_script_of_the_checkout_is_recorded_as_the_script(monkeypatch):
    from bidex.provenance import command_line

    monkeypatch.setattr("sys.argv", [str(ROOT / "scripts" / "tune_reach.py"), "--trials", "4"])
    assert command_line() == "python scripts/tune_reach.py --trials 4"
    monkeypatch.setattr("sys.argv", ["/usr/bin/bidex", "eval", "table1"])
    assert command_line() == "bidex eval table1"


def test_dirty_means_changed_code_not_a_result_being_written(tmp_path, monkeypatch):
    import bidex.provenance as provenance_module

    def git(*args: str) -> None:
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "results").mkdir()
    (tmp_path / "code.py").write_text("X = 1\n")
    (tmp_path / "results" / "table.json").write_text("{}\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    monkeypatch.setattr(provenance_module, "ROOT", tmp_path)
    assert provenance_module.git_dirty() is False
    (tmp_path / "results" / "table.json").write_text('{"rows": []}\n')  # a run writing
    (tmp_path / "notes.txt").write_text("untracked\n")
    assert provenance_module.git_dirty() is False
    (tmp_path / "code.py").write_text("X = 2\n")
    assert provenance_module.git_dirty() is True
