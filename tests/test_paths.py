"""bidex.paths: the checkout's models and data are found from any working directory."""

import subprocess
import sys

from bidex.paths import ROOT, repo_path


def test_a_relative_input_falls_back_to_the_checkout(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert repo_path("models/affordance.pt") == ROOT / "models" / "affordance.pt"
    assert repo_path("data/affordance").is_dir()


def test_the_working_directory_wins_and_absolute_paths_stay(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "affordance.pt").write_bytes(b"mine")
    assert repo_path("models/affordance.pt").resolve() == tmp_path / "models" / "affordance.pt"
    elsewhere = tmp_path / "nowhere.pt"
    assert repo_path(elsewhere) == elsewhere


def test_a_path_found_nowhere_is_returned_as_given(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert str(repo_path("models/no_such.pt")) == "models/no_such.pt"


def test_the_commands_read_the_committed_dataset_from_another_directory(tmp_path):
    # `bidex labels` reads data/affordance (default --data) and the object's shard
    out = subprocess.run([sys.executable, "-m", "bidex.cli", "labels", "--object", "box/000",
                          "--png", str(tmp_path / "box.png")],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "box.png").stat().st_size > 0
