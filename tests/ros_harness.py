"""Real-process ROS test harness for single nodes (not a test module; imported by the
test_*_node.py files).

- :class:`NodeUnderTest` starts ``python -m <module> --ros-args ...`` in the environment of
  :func:`bidex.ros_env.ros_env` (loopback only, the test module's own domain), collects its
  output and waits for its ``BIDEX_READY <name>`` line, and stops it with SIGINT (then
  SIGKILL) so nothing outlives the test module.
- :class:`Probe` is a client process speaking JSON lines (one request in, one ``REPLY {...}``
  line out) whose handlers come from the test module; :data:`PROBE_PRELUDE` gives them an
  rclpy node (``node``), ``call(srv_type, name, request, timeout)`` (spins until the answer
  or the timeout; returns (response or None, seconds)) and ``collect(msg_type, topic, qos)``
  (a list that fills with received messages while the probe spins); another ``prelude`` can
  stand in for it (test_ros_graph's gives ``bidex.client``).
- :func:`running_node` and :func:`running_probe` wrap both for a module-scoped fixture, and
  :func:`answered` checks that a probe's service call came back in time.

The test process itself need not have the ROS environment.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INSTALL = ROOT / "ros_ws" / "install"
#: ``pytestmark = needs_ros_build``: the module needs the built ROS interfaces
needs_ros_build = pytest.mark.skipif(
    not INSTALL.is_dir(),
    reason="ros_ws/install does not exist: run `bash scripts/setup_ros.sh .venv` first",
)

PROBE_PRELUDE = """
    import json, sys, time
    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    rclpy.init()
    node = rclpy.create_node("bidex_test_probe")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    _clients = {}

    def spin_until(done, timeout):
        deadline = time.monotonic() + timeout
        while not done() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        return done()

    def call(srv_type, name, request, timeout=30.0):
        if name not in _clients:
            _clients[name] = node.create_client(srv_type, name)
        cli = _clients[name]
        t0 = time.monotonic()
        if not spin_until(cli.service_is_ready, timeout):
            return None, time.monotonic() - t0
        fut = cli.call_async(request)
        spin_until(fut.done, max(0.1, timeout - (time.monotonic() - t0)))
        if not fut.done():
            cli.remove_pending_request(fut)
            return None, time.monotonic() - t0
        return fut.result(), time.monotonic() - t0

    def collect(msg_type, topic, qos):
        inbox = []
        node.create_subscription(msg_type, topic, inbox.append, qos)
        return inbox

    def close_probe():
        node.destroy_node()
        rclpy.try_shutdown()
"""

PROBE_LOOP = """
    print("REPLY " + json.dumps({"ok": True, "ready": True}), flush=True)
    for line in sys.stdin:
        try:
            a = json.loads(line)
            out = {"ok": True, **HANDLERS[a["cmd"]](a)}
        except Exception as exc:
            import traceback
            out = {"ok": False, "error": f"{type(exc).__name__}: {exc}",
                   "trace": traceback.format_exc()[-2000:]}
        print("REPLY " + json.dumps(out), flush=True)
    close_probe()
"""


def param_arg(name: str, value) -> str:
    """``name:=value`` in ROS parameter syntax (bools lower-case, floats with a point)."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, float):
        text = repr(value)
    else:
        text = str(value) if value != "" else '""'
    return f"{name}:={text}"


#: each ROS test module's first domain id; :func:`domain_id` adds this pytest process's slot
#: (bidex.ros_env.claim_slot: one of DOMAIN_SPREAD that no other live process holds), so the
#: modules of one session stay apart and up to 8 sessions at once never share a domain. A module
#: has DOMAIN_RANGES[module] ranges of DOMAIN_SPREAD ids (default 1). All below 74:
#: bidex.graph_cmds.free_domain_id (the commands' graphs) takes 74-101. Ids above 101 are
#: left alone: on Linux their DDS ports can fall into the ephemeral port range (ROS 2 docs,
#: "The ROS_DOMAIN_ID").
DOMAIN_OFFSETS = {"test_affordance_node": 1, "test_refine_node": 9, "test_ik_filter_node": 25,
                  "test_grasp_graph": 33, "test_ros_graph": 41, "test_ros_interfaces": 49,
                  "test_ros_node": 57, "test_graph_lift": 65}  # fmt: skip
DOMAIN_RANGES = {"test_refine_node": 2}  # its timed-out-request test runs a second node
DOMAIN_SPREAD = 8


def domain_id(module: str, graph: int = 0) -> int:
    """The ROS_DOMAIN_ID of test module ``module`` (a key of :data:`DOMAIN_OFFSETS`) in this
    pytest process; ``graph`` picks one of the module's :data:`DOMAIN_RANGES` ranges (a module
    that runs a second graph beside its first gets a range for it, not ``DOMAIN + 1``, which
    is the next session's id or the next module's)."""
    from bidex.ros_env import claim_slot

    ranges = DOMAIN_RANGES.get(module, 1)
    if not 0 <= graph < ranges:
        raise ValueError(f"{module} has {ranges} domain range(s), not {graph + 1}")
    return DOMAIN_OFFSETS[module] + graph * DOMAIN_SPREAD + claim_slot("tests", DOMAIN_SPREAD)


def ros_test_env(domain: int) -> dict[str, str]:
    from bidex.ros_env import ros_env

    return ros_env(domain)


class NodeUnderTest:
    """One node process; see the module docstring."""

    def __init__(self, module: str, name: str, env: dict[str, str],
                 params: dict[str, object] | None = None,
                 ros_args: Sequence[str] = ()) -> None:  # fmt: skip
        argv = [sys.executable, "-m", module, "--ros-args", "-r", f"__node:={name}"]
        for k, v in (params or {}).items():
            argv += ["-p", param_arg(k, v)]
        argv += list(ros_args)  # e.g. "-r", "__ns:=/rig", "-r", "from:=to"
        self.name = name
        self.lines: list[str] = []
        self.ready = threading.Event()
        self.proc = subprocess.Popen(argv, env=env, cwd=ROOT, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1, start_new_session=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if line.startswith(f"BIDEX_READY {self.name}"):
                self.ready.set()

    def wait_ready(self, timeout: float = 90.0) -> float:
        t0 = time.monotonic()
        while not self.ready.wait(0.2):
            if self.proc.poll() is not None:
                raise AssertionError(f"{self.name} exited ({self.proc.returncode}):\n"
                                     + self.output())  # fmt: skip
            if time.monotonic() - t0 > timeout:
                raise AssertionError(f"{self.name} not ready in {timeout} s:\n" + self.output())
        return time.monotonic() - t0

    def stop_cleanly(self) -> None:
        """Stop; fail with the exit status and the last output lines unless it exited as a
        node should on SIGINT (0, or killed by the signal itself)."""
        code = self.stop()
        if code not in (0, -2, 130):
            raise AssertionError(f"{self.name} exited with {code}; its last output:\n"
                                 + self.output(80))  # fmt: skip

    def output(self, n: int = 40) -> str:
        return "\n".join(self.lines[-n:])

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 15.0) -> int:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                # Stuck after SIGINT: SIGABRT first, so that faulthandler (which every node
                # enables) writes each thread's stack into the output the failure shows.
                self.lines.append(f"[harness] no exit {timeout:.0f} s after SIGINT: SIGABRT")
                os.kill(self.proc.pid, signal.SIGABRT)
                try:
                    self.proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pass
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)  # what is left of its group
                except ProcessLookupError:
                    pass
                self.proc.wait(timeout=5)
                time.sleep(0.5)  # the reader thread takes in the last lines
        return self.proc.returncode


class Probe:
    """A client process running ``prelude + code + PROBE_LOOP``; ``code`` must define
    ``HANDLERS = {cmd: fn(args) -> dict}``, and the prelude ``close_probe()``."""

    def __init__(self, code: str, env: dict[str, str], prelude: str = PROBE_PRELUDE) -> None:
        src = (textwrap.dedent(prelude) + textwrap.dedent(code)
               + textwrap.dedent(PROBE_LOOP))  # fmt: skip
        self.err = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen([sys.executable, "-c", src], env=env, cwd=ROOT, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.err, bufsize=1)  # fmt: skip
        self.replies: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self._get(90.0)

    def _read(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("REPLY "):
                self.replies.put(json.loads(line[len("REPLY "):]))
        self.replies.put(None)

    def _get(self, timeout: float) -> dict:
        try:
            reply = self.replies.get(timeout=timeout)
        except queue.Empty:
            msg = f"probe gave no answer within {timeout} s{self.stderr()}"
            raise AssertionError(msg) from None
        if reply is None:
            raise AssertionError(f"probe exited ({self.proc.poll()}){self.stderr()}")
        return reply

    def stderr(self) -> str:
        self.err.seek(0)
        tail = self.err.read()[-3000:]
        return f"; probe stderr:\n{tail}" if tail else ""

    def __call__(self, cmd: str, timeout: float = 30.0, **args) -> dict:
        self.proc.stdin.write(json.dumps({"cmd": cmd, "timeout": timeout, **args}) + "\n")
        self.proc.stdin.flush()
        reply = self._get(timeout + 30.0)
        assert reply["ok"], reply["error"] + "\n" + reply.get("trace", "")
        return reply

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self.err.close()


@contextmanager
def running_node(module: str, name: str, domain: int, params: dict[str, object] | None = None,
                 ready_timeout: float = 120.0,
                 ros_args: Sequence[str] = ()) -> Iterator[NodeUnderTest]:  # fmt: skip
    """A ready node in ``domain``, stopped cleanly (checked) at the end."""
    node = NodeUnderTest(module, name, ros_test_env(domain), params, ros_args)
    try:
        node.wait_ready(ready_timeout)
        yield node
    finally:
        node.stop_cleanly()


@contextmanager
def running_probe(code: str, domain: int) -> Iterator[Probe]:
    probe = Probe(code, ros_test_env(domain))
    try:
        yield probe
    finally:
        probe.close()


def answered(reply: dict, timeout: float) -> dict:
    """``reply`` of a probe handler that calls a service: it must have been answered, within
    ``timeout`` seconds."""
    assert reply["answered"], f"no answer within {timeout} s"
    assert reply["seconds"] < timeout
    return reply
