"""bidex.ros_env's clean-up of Fast DDS shared memory that dead processes left behind.

A Fast DDS participant holds an exclusive lock on ``<name>_el`` beside each of its segment and
port files for as long as it lives; the files of an owner that is gone can be locked by anyone.
The test plays both: one owner alive (this process holds its lock through another open file,
which ``flock`` treats as another holder) and one gone."""

from __future__ import annotations

import fcntl
import os

from bidex.ros_env import remove_stale_shm


def _files(root, base: str, size: int, port: bool = False) -> list:
    made = [root / base, root / f"{base}_el"]
    if port:
        made += [root / f"{base}_sl", root / f"sem.{base}_mutex"]
    for path in made:
        path.write_bytes(b"\0" * (size if path.name == base else 0))
    return made


def test_only_files_whose_owner_is_gone_are_removed(tmp_path):
    dead_segment = _files(tmp_path, "fastrtps_00a4accca64ac480", 4096)
    dead_port = _files(tmp_path, "fastrtps_port7411", 512, port=True)
    live_segment = _files(tmp_path, "fastrtps_d046cdc76e458add", 2048)
    other = tmp_path / "lttng-ust-wait-6"
    other.write_bytes(b"x")
    held = os.open(live_segment[1], os.O_RDWR)
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the live owner's lock
    try:
        assert remove_stale_shm(tmp_path, dry_run=True) == (6, 4096 + 512)
        assert all(p.exists() for p in dead_segment + dead_port)  # a dry run removes nothing
        assert remove_stale_shm(tmp_path) == (6, 4096 + 512)
    finally:
        os.close(held)
    assert not any(p.exists() for p in dead_segment + dead_port)
    assert all(p.exists() for p in live_segment) and other.exists()
    assert remove_stale_shm(tmp_path) == (2, 2048)  # its owner gone too, now
    assert remove_stale_shm(tmp_path / "missing") == (0, 0)
