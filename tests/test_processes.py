"""Pool workers die with their parent (bidex_common.processes.die_with_parent)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

PARENT = textwrap.dedent("""
    import os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context
    from bidex_common.processes import die_with_parent

    def work(path):
        with open(path, "w") as fh:
            fh.write(str(os.getpid()))
        time.sleep(120)

    if __name__ == "__main__":
        initializer = die_with_parent if sys.argv[2] == "guarded" else None
        with ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=initializer,
                                 initargs=(os.getpid(),) if initializer else ()) as pool:
            pool.submit(work, sys.argv[1]).result()
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as fh:  # a zombie is dead too
        return fh.read().split(")")[-1].split()[0] != "Z"


def _worker_of_killed_parent(tmp_path, mode: str) -> int:
    script, pid_file = tmp_path / "parent.py", tmp_path / f"worker_{mode}.pid"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script), str(pid_file), mode])
    deadline = time.monotonic() + 60
    while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.1)
    worker = int(pid_file.read_text())
    parent.send_signal(signal.SIGKILL)  # no clean-up code of the parent runs
    parent.wait()
    deadline = time.monotonic() + 10
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.1)
    return worker


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux only")
def test_a_guarded_worker_exits_when_its_parent_is_killed(tmp_path):
    assert not _alive(_worker_of_killed_parent(tmp_path, "guarded"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux only")
def test_an_unguarded_worker_outlives_its_parent(tmp_path):
    worker = _worker_of_killed_parent(tmp_path, "plain")
    try:
        assert _alive(worker)  # the failure die_with_parent prevents (the test can fail)
    finally:
        os.kill(worker, signal.SIGKILL)

