"""bidex_common/ros_node.py, the life cycle the node processes share: the executor's worker
pool is stopped and joined before a node is destroyed (rclpy's own shutdown does not wait for
running callbacks), rclpy's shutdown race ends a node normally while a live failure still fails
it, and a node process ends through ``exit_process`` with its status and its
output flushed. The checks run in child processes with the ROS environment (bidex.ros_env).
Skipped when ros_ws/install does not exist."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from ros_harness import ROOT, domain_id, needs_ros_build, ros_test_env

pytestmark = needs_ros_build

DOMAIN = domain_id("test_ros_node")
POOL = r"""
import threading, time, json, sys
import rclpy
from rclpy.executors import MultiThreadedExecutor
from bidex_common.ros_node import stop_thread_pool

SLEEP_S, JOIN_S = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = rclpy.create_node("pool_probe")
started, finished = threading.Event(), threading.Event()

def slow():
    if started.is_set():
        return
    started.set()
    time.sleep(SLEEP_S)  # a request being served when the node is told to stop
    finished.set()

node.create_timer(0.01, slow)
executor = MultiThreadedExecutor(num_threads=2)
executor.add_node(node)
spinner = threading.Thread(target=executor.spin, daemon=True)
spinner.start()
assert started.wait(10.0)
executor.shutdown(timeout_sec=0.1)
stopped_during_callback = finished.is_set()
t0 = time.monotonic()
done = stop_thread_pool(executor, timeout_s=JOIN_S)
print(json.dumps({"done": done, "finished": finished.is_set(),
                  "finished_before_join": stopped_during_callback,
                  "join_s": time.monotonic() - t0}), flush=True)
if done:
    node.destroy_node()
rclpy.try_shutdown()
"""


def _child_json(code: str, *args: str) -> dict:
    """The last JSON line a child process running ``code`` printed (ROS environment)."""
    import json

    proc = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT,
                          env=ros_test_env(DOMAIN), capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(lines[-1])


def run_pool(sleep_s: float, join_s: float) -> dict:
    return _child_json(POOL, str(sleep_s), str(join_s))


def test_stop_thread_pool_waits_for_a_running_callback():
    out = run_pool(sleep_s=1.0, join_s=5.0)
    # rclpy's shutdown returned while the callback still slept; the join waited for it
    assert not out["finished_before_join"]
    assert out["done"] and out["finished"]


def test_stop_thread_pool_gives_up_after_its_timeout():
    out = run_pool(sleep_s=4.0, join_s=0.2)
    assert not out["done"] and not out["finished"]
    assert out["join_s"] < 2.0


def test_exit_process_flushes_and_returns_the_status():
    code = textwrap.dedent("""
        import sys
        from bidex_common.ros_node import exit_process
        sys.stdout.write("no newline, still written")
        exit_process(3)
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ros_test_env(DOMAIN),
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert proc.stdout.endswith("no newline, still written")


SPIN = r"""
import sys
import rclpy
import rclpy.context
from bidex_common.ros_node import spin_node

MODE = sys.argv[1]
# rclpy's signal handler shuts the context down from another thread. When that lands between
# MultiThreadedExecutor.spin's ok() check and its wait, rcl is handed a dead context. "race"
# makes it land there every time: ok() answers True once more after the shutdown.
real_ok = rclpy.context.Context.ok
lie = {"armed": False, "left": 1}

def ok(self):
    value = real_ok(self)
    if not value and lie["armed"] and lie["left"] > 0:
        lie["left"] -= 1
        return True
    return value

rclpy.context.Context.ok = ok

def make():
    node = rclpy.create_node("spin_probe")
    def tick():
        if MODE == "race":
            lie["armed"] = True
            rclpy.shutdown()  # what the signal handler's deferred shutdown does
        else:
            raise RuntimeError("a callback failed while the node ran")
    node.create_timer(0.05, tick)
    return node

print("returned", spin_node(make, "spin_probe", "spin_probe ready", before_stop=None),
      flush=True)
"""


def run_spin(mode: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SPIN, mode], cwd=ROOT,
                          env=ros_test_env(DOMAIN), capture_output=True, text=True,
                          timeout=120)  # fmt: skip


def test_the_shutdown_race_ends_the_node_with_status_0():
    """The race made perception exit 1 once at the end of a full test run: rclpy raised
    RCLError out of spin() and spin_node let it escape."""
    proc = run_spin("race")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "returned 0" in proc.stdout
    # rcl refuses the dead context where the wait starts: its timeout timer, or the wait set
    assert "stopped during shutdown (RCLError: failed to " in proc.stderr
    assert "the given context is not valid" in proc.stderr


def test_a_failure_while_the_context_is_live_still_fails_the_node():
    proc = run_spin("fail")
    assert proc.returncode == 1
    assert "RuntimeError: a callback failed while the node ran" in proc.stderr
    assert "returned" not in proc.stdout and "stopped during shutdown" not in proc.stderr


@pytest.mark.parametrize("profile, expected", [
    ("ours", "SYSTEM_DEFAULT"), ("none", "LOCALHOST")])  # fmt: skip
def test_ros_entry_points_force_loopback_discovery_over_an_inherited_setting(profile, expected):
    """The network rule holds even when the shell asks for SUBNET: loopback_only (called by
    spin_node, the sim's main and the client before rclpy.init) and `import bidex.cli` set
    the variable that rmw reads, at the C level where rmw reads it: SYSTEM_DEFAULT under the
    project's loopback-only Fast DDS profile (rmw then keeps its transports), else
    LOCALHOST."""
    code = textwrap.dedent("""
        import ctypes, os
        libc = ctypes.CDLL(None)
        libc.getenv.restype = ctypes.c_char_p
        key = b"ROS_AUTOMATIC_DISCOVERY_RANGE"
        before = libc.getenv(key).decode()
        from bidex_common.ros_node import loopback_only
        loopback_only()
        after = libc.getenv(key).decode()
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        import bidex.cli  # noqa: F401
        print(before, after, libc.getenv(key).decode())
    """)
    env = ros_test_env(DOMAIN) | {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}
    if profile == "none":
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = ""
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["SUBNET", expected, "LOCALHOST"]


def test_the_loopback_profile_is_recognised_by_the_node_side_check():
    """bidex.ros_env writes the profile, bidex_common.ros_node recognises it by its transport
    id: the two spellings must agree."""
    from bidex.ros_env import LOOPBACK_TRANSPORT_ID, discovery_range, fastdds_profile_path

    code = "from bidex_common.ros_node import LOOPBACK_TRANSPORT_ID as t; print(t)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ros_test_env(DOMAIN),
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.stdout.split() == [LOOPBACK_TRANSPORT_ID], proc.stderr[-2000:]
    assert discovery_range(fastdds_profile_path()) == "SYSTEM_DEFAULT"
    assert discovery_range(None) == "LOCALHOST"


def test_a_bad_camera_extrinsic_is_refused_not_fatal():
    code = textwrap.dedent("""
        from geometry_msgs.msg import TransformStamped
        from bidex_perception.node import transform_of
        msg = TransformStamped()
        msg.transform.rotation.w = 1.0
        msg.transform.translation.x = 0.5
        assert transform_of(msg)[0, 3] == 0.5
        for field, value in (("w", 0.0), ("w", float("nan"))):
            setattr(msg.transform.rotation, field, value)
            try:
                transform_of(msg)
            except ValueError as exc:
                print(exc)
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ros_test_env(DOMAIN),
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.splitlines() == ["the rotation quaternion is zero",
                                        "the transform is not finite"]  # fmt: skip


@pytest.mark.parametrize("module, param", [
    ("bidex_refine.node", "min_points:=many"),  # a string for an integer parameter
    ("bidex_sim_bridge.node", "object_id:=nosuch/000"),  # an unknown object
    ("bidex_arm_ik.executor_node", "executor_threads:=1"),  # no thread left for timeouts
], ids=["wrong-type", "sim-unknown-object", "executor-one-thread"])  # fmt: skip
def test_a_bad_parameter_is_exit_status_2_with_the_reason(module, param):
    proc = subprocess.run([sys.executable, "-m", module, "--ros-args", "-p", param], cwd=ROOT,
                          env=ros_test_env(DOMAIN), capture_output=True, text=True,
                          timeout=180)  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "cannot start:" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]


SIM_TIME = r"""
import json, sys
import rclpy
from rclpy.parameter import Parameter
from bidex_common.ros_node import declare_parameters

rclpy.init()
out = {}
node = rclpy.create_node("sim_time_probe")
declare_parameters(node, {"timeout_s": (5.0, "a timeout")})
r = node.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, True)])[0]
out["set_true"] = [r.successful, r.reason]
out["clock_is_ros_time_now"] = node.get_parameter("use_sim_time").value
r = node.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, False)])[0]
out["set_false"] = [r.successful, r.reason]
started = rclpy.create_node("sim_time_probe2",
                            parameter_overrides=[Parameter("use_sim_time", value=True)])
try:
    declare_parameters(started, {"timeout_s": (5.0, "a timeout")})
    out["start"] = "accepted"
except ValueError as exc:
    out["start"] = str(exc)
print(json.dumps(out), flush=True)
rclpy.try_shutdown()
"""


def test_use_sim_time_is_refused_at_start_and_later():
    """Nothing publishes /clock in this graph: with use_sim_time set, every ROS-clock wait of a
    node would freeze, so the shared parameter code refuses it (``ros2 param set ...
    use_sim_time true`` gets the reason) and a node started with it does not start."""
    import json

    proc = subprocess.run([sys.executable, "-c", SIM_TIME], cwd=ROOT, env=ros_test_env(DOMAIN),
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = json.loads(lines[-1])
    assert out["set_true"][0] is False and "/clock" in out["set_true"][1], out
    assert out["clock_is_ros_time_now"] is False
    assert out["set_false"] == [True, ""], out
    assert out["start"].startswith("use_sim_time: refused"), out


READ_ONLY = r"""
import json
import rclpy
from rclpy.parameter import Parameter
from bidex_common.ros_node import declare_parameters

rclpy.init()
out = {}
table = {"timeout_s": (5.0, "a timeout"), "threads": (2, "threads"), "name": ("x", "a name")}
ranges = {"timeout_s": (0.1, 60.0), "threads": (1, 8)}
node = rclpy.create_node("read_only_probe")
declare_parameters(node, table, ranges)
d = node.describe_parameters(["timeout_s", "threads", "name"])
out["read_only"] = [x.read_only for x in d]
out["float_range"] = [[r.from_value, r.to_value] for r in d[0].floating_point_range]
out["int_range"] = [[r.from_value, r.to_value] for r in d[1].integer_range]
r = node.set_parameters([Parameter("timeout_s", value=7.0)])[0]
out["set"] = [r.successful, r.reason]
bad = rclpy.create_node("read_only_probe2",
                        parameter_overrides=[Parameter("timeout_s", value=600.0)])
try:
    declare_parameters(bad, table, ranges)
    out["out_of_range"] = "accepted"
except Exception as exc:
    out["out_of_range"] = type(exc).__name__ + ": " + str(exc)
print(json.dumps(out), flush=True)
rclpy.try_shutdown()
"""


def test_parameters_are_read_only_with_their_ranges_in_the_descriptors():
    """What ``ros2 param describe`` shows a ROS user: read-only parameters (read once, at
    start) with their allowed range; a start value outside it fails the start naming it."""
    import json

    proc = subprocess.run([sys.executable, "-c", READ_ONLY], cwd=ROOT, env=ros_test_env(DOMAIN),
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = json.loads(lines[-1])
    assert out["read_only"] == [True, True, True], out
    assert out["float_range"] == [[0.1, 60.0]] and out["int_range"] == [[1, 8]], out
    assert out["set"][0] is False and "read-only" in out["set"][1], out
    assert "timeout_s" in out["out_of_range"] and out["out_of_range"] != "accepted", out


WAKEUPS = r"""
import json, sys, threading, time
import rclpy
from rclpy.executors import MultiThreadedExecutor
from std_msgs.msg import String
from bidex_common.ros_node import SubmitOnceExecutor

KIND = sys.argv[1]
rclpy.init()
listener, talker = rclpy.create_node("wakeup_listener"), rclpy.create_node("wakeup_talker")
got = []
listener.create_subscription(String, "wakeup_probe", lambda m: got.append(m.data), 10)
pub = talker.create_publisher(String, "wakeup_probe", 10)
executor = (SubmitOnceExecutor if KIND == "submit_once" else MultiThreadedExecutor)(2)
executor.add_node(listener)
stop = threading.Event()

def talk():  # 50 Hz, like the sim's /joint_states, from outside the executor
    while not stop.wait(0.02):
        pub.publish(String(data="x"))

threading.Thread(target=talk, daemon=True).start()
spins, t0 = 0, time.monotonic()
while len(got) < 60 and time.monotonic() - t0 < 30:
    executor.spin_once(timeout_sec=0.5)
    spins += 1
stop.set()
print(json.dumps({"messages": len(got), "spins": spins}), flush=True)
executor.shutdown()
rclpy.try_shutdown()
"""

CALLBACKS = r"""
import json, sys
import rclpy
from rclpy.callback_groups import ReentrantCallbackGroup
from std_srvs.srv import Trigger
from bidex_common.ros_node import SubmitOnceExecutor

rclpy.init()
node = rclpy.create_node("callbacks_probe")
group = ReentrantCallbackGroup()
node.create_service(Trigger, "probe_inner", lambda rq, rs: setattr(rs, "success", True) or rs,
                    callback_group=group)
inner = node.create_client(Trigger, "probe_inner", callback_group=group)

async def outer(rq, rs):  # a coroutine that awaits another service, as the executor node does
    rs.success = (await inner.call_async(Trigger.Request())).success
    rs.message = "awaited"
    return rs

node.create_service(Trigger, "probe_outer", outer, callback_group=group)
outer_client = node.create_client(Trigger, "probe_outer", callback_group=group)
executor = SubmitOnceExecutor(2)
executor.add_node(node)
out = {}
assert outer_client.wait_for_service(10.0)
future = outer_client.call_async(Trigger.Request())
executor.spin_until_future_complete(future, timeout_sec=20.0)
out["awaited"] = future.done() and future.result().message == "awaited"

def fail():
    raise RuntimeError("a failing callback")

node.create_timer(0.01, fail, callback_group=group)
try:
    for _ in range(200):
        executor.spin_once(timeout_sec=0.5)
    out["raised"] = ""
except RuntimeError as exc:
    out["raised"] = str(exc)
print(json.dumps(out), flush=True)
executor.shutdown()
rclpy.try_shutdown()
"""


def test_the_node_executor_wakes_about_once_per_message():
    ours = _child_json(WAKEUPS, "submit_once")
    assert ours["messages"] >= 60
    assert ours["spins"] < 3 * ours["messages"], ours  # measured: one per message


def test_the_node_executor_resumes_coroutines_and_raises_callback_errors():
    out = _child_json(CALLBACKS)
    assert out["awaited"], out
    assert out["raised"] == "a failing callback", out
