"""The life cycle every service node of the graph shares: parameters, start-up, spin, shutdown.

Node adapters only (like :mod:`bidex_common.ros_msgs`, tests/test_architecture.py enforces
it). Each node file keeps its own ``PARAMETERS`` table (name -> (default, description)) and
its callbacks; what was the same in all of them lives here once:

- :func:`declare_parameters`: declare every entry of the table with its description (so
  ``ros2 param describe`` documents it) and return the values as a dict;
- :class:`ManagedNode`: every node of the graph is a ROS 2 lifecycle node
  (``rclpy.lifecycle``): ``/<node>/get_state``, ``/<node>/change_state`` and the other
  lifecycle services, ``ros2 lifecycle set /refine deactivate`` works; configure runs the
  node's ``warm_up()``; while not active a node serves nothing (its services answer "not
  active", the sim's clock and sensors stop) and says so;
- :func:`spin_node`: ``rclpy.init``; build the node (a bad parameter is an exit status 2 with
  the reason on stderr, not a traceback); configure and, with ``autostart`` (a parameter,
  default true), activate it; print the ready line the launcher waits for once it is active;
  spin a :class:`SubmitOnceExecutor` (rclpy's MultiThreadedExecutor without its busy spin;
  :func:`spin_until_shutdown`: its waits are bounded, so a lost wake-up cannot keep it from
  seeing the shutdown); on Ctrl-C or an external shutdown let ``before_stop`` wait for a
  request in progress, then shut down in order;
- :func:`ended_by_shutdown`: rclpy's shutdown race (an error raised on the context the signal
  handler just shut down) is a normal stop, status 0, not a crash.
"""

from __future__ import annotations

import faulthandler
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import rclpy
from lifecycle_msgs.msg import State
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import ParameterException
from rclpy.executors import (
    ConditionReachedException,
    ExternalShutdownException,
    MultiThreadedExecutor,
    ShutdownException,
    TimeoutException,
)
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node

EXIT_BAD_PARAMETERS = 2
POOL_JOIN_TIMEOUT_S = 5.0
#: the longest one wait of a node's executor lasts before the context is checked again
SPIN_POLL_S = 0.5
#: the longest the executor's main thread waits for a worker thread to take up a callback
HANDOVER_WAIT_S = 0.05
SIM_TIME_REFUSED = ("use_sim_time: refused, nothing in this graph publishes /clock (the sim "
                    "node runs in wall time); request timeouts run on a steady clock")


#: the transport id of the project's loopback-only Fast DDS profile (bidex.ros_env writes it)
LOOPBACK_TRANSPORT_ID = "bidex_udp_loopback"


def loopback_only() -> None:
    """Keep this process's DDS traffic on loopback, whatever the inherited environment says
    (the project's network rule); rmw reads it when rclpy initialises a context, so call this
    before ``rclpy.init``. Every ROS entry point of the project does.

    With the project's Fast DDS profile in effect (``FASTRTPS_DEFAULT_PROFILES_FILE``, written
    by bidex.ros_env: UDPv4 on 127.0.0.1 only, shared memory, loopback peers, no multicast)
    the discovery range is ``SYSTEM_DEFAULT``, so that rmw keeps the profile's transports
    (with ``LOCALHOST`` it adds a UDP transport of its own whose sockets bind 0.0.0.0);
    without it ``LOCALHOST``."""
    path = os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", "")
    try:
        with open(path) as f:
            text = f.read() if path else ""
    except (OSError, UnicodeDecodeError):
        text = ""
    ours = (f"<transport_id>{LOOPBACK_TRANSPORT_ID}</transport_id>" in text
            and "<useBuiltinTransports>false</useBuiltinTransports>" in text)  # fmt: skip
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT" if ours else "LOCALHOST"


#: the parameters every managed node declares besides its own table
LIFECYCLE_PARAMETERS: dict[str, tuple[Any, str]] = {
    "autostart": (True, "configure and activate at start (false: stay unconfigured until "
                  "`ros2 lifecycle set <node> configure`, then activate)"),
}
_STATE_LABELS = {State.PRIMARY_STATE_UNCONFIGURED: "unconfigured",
                 State.PRIMARY_STATE_INACTIVE: "inactive", State.PRIMARY_STATE_ACTIVE: "active",
                 State.PRIMARY_STATE_FINALIZED: "finalized"}  # fmt: skip


class ManagedNode(LifecycleNode):
    """A graph node with the ROS 2 managed life cycle (module docstring). Subclasses build
    their entities in ``__init__`` as before, may define ``warm_up()`` (run on configure), and
    start each request handler with ``if not self.active: ...`` (:meth:`inactive_reason`)."""

    def __init__(self, node_name: str, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        self._active = False
        self._state = State.PRIMARY_STATE_UNCONFIGURED
        self.ready_line = ""  # printed on the first activation (spin_node sets it)

    @property
    def active(self) -> bool:
        return self._active

    def lifecycle_state(self) -> str:
        return _STATE_LABELS.get(self._state, str(self._state))

    def inactive_reason(self) -> str:
        """Why a request is refused now ("" while active)."""
        if self._active:
            return ""
        name = self.get_fully_qualified_name()
        return (f"node {name} is not active (lifecycle state {self.lifecycle_state()}): "
                f"`ros2 lifecycle set {name} activate`")

    def on_configure(self, state) -> TransitionCallbackReturn:
        warm_up = getattr(self, "warm_up", None)
        if warm_up is not None:
            warm_up()
        self._state = State.PRIMARY_STATE_INACTIVE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        result = super().on_activate(state)
        self._active = True
        self._state = State.PRIMARY_STATE_ACTIVE
        self.get_logger().info("active")
        if self.ready_line:
            print(self.ready_line, flush=True)
            self.ready_line = ""
        return result

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._active = False
        self._state = State.PRIMARY_STATE_INACTIVE
        self.get_logger().info("inactive: requests are refused until activated")
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._state = State.PRIMARY_STATE_UNCONFIGURED
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._active = False
        self._state = State.PRIMARY_STATE_FINALIZED
        return TransitionCallbackReturn.SUCCESS


def start_managed(node: Node, ready_line: str) -> None:
    """Configure and (``autostart``) activate a :class:`ManagedNode`; the ready line comes on
    activation, now or when ``ros2 lifecycle set`` activates it. A plain node: print it now."""
    if not isinstance(node, ManagedNode):
        print(ready_line, flush=True)
        return
    node.ready_line = ready_line
    autostart = bool(node.get_parameter("autostart").value) if node.has_parameter(
        "autostart") else True  # fmt: skip
    if not autostart:
        node.get_logger().info("autostart false: unconfigured until `ros2 lifecycle set "
                               f"{node.get_fully_qualified_name()} configure`")  # fmt: skip
        return
    if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
        raise RuntimeError("configure failed")
    if node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
        raise RuntimeError("activate failed")


def declare_parameters(node: Node, parameters: Mapping[str, tuple[Any, str]],
                       ranges: Mapping[str, tuple[float, float]] | None = None
                       ) -> dict[str, Any]:  # fmt: skip
    """Declare ``name -> (default, description)`` on ``node``; the values as given at launch.

    The nodes read their parameters once, at start, so each is declared ``read_only`` (a later
    ``ros2 param set`` is refused: accepting it would change nothing, silently), and
    ``ranges[name] = (lo, hi)`` puts the allowed range in its descriptor (an integer or
    floating-point range, which rclpy enforces at start: a value outside fails the start with
    the parameter's name). ``use_sim_time``
    true is refused too, at start (ValueError) and later: nothing in this graph publishes
    ``/clock``, so every ROS-clock wait would freeze (the nodes' timeouts run on steady
    clocks, but their message stamps and timers would stop)."""
    if node.get_parameter("use_sim_time").value:
        raise ValueError(SIM_TIME_REFUSED)
    if isinstance(node, ManagedNode):
        parameters = {**parameters, **LIFECYCLE_PARAMETERS}
    for name, (default, text) in parameters.items():
        desc = ParameterDescriptor(description=text, read_only=True)
        if ranges and name in ranges:
            lo, hi = ranges[name]
            if isinstance(default, bool) or not isinstance(default, (int, float)):
                raise TypeError(f"parameter {name}: a range needs a numeric default")
            if isinstance(default, int):
                desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
            else:
                desc.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                                to_value=float(hi), step=0.0)]
        node.declare_parameter(name, default, desc)

    def refuse(changed) -> SetParametersResult:
        # (the node's own parameters are read_only: rclpy refuses them before this runs)
        if any(p.name == "use_sim_time" and p.value for p in changed):
            return SetParametersResult(successful=False, reason=SIM_TIME_REFUSED)
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(refuse)
    return {name: node.get_parameter(name).value for name in parameters}


class SubmitOnceExecutor(MultiThreadedExecutor):
    """rclpy's MultiThreadedExecutor without its busy spin: a ready callback is handed to a
    worker thread once, and the main thread waits until a worker has taken it up.

    With rclpy 7.1.6 (Jazzy) the base class spins while a callback it handed over is still
    queued: its wait returns at once with nothing ready, the task is yielded again as "in
    progress" and handed over again, until a worker thread wins the GIL from the spinning
    main thread. Measured on this machine: one node with one 50 Hz subscription, 0.9 of a
    core (0.04 with the SingleThreadedExecutor); an idle graph of six nodes, 1.2 of the 2
    cores, which a grasp request's refinement then did not get. Here a task is handed over
    again only after its last hand-over has finished (a coroutine's task that awaits a future
    is handed over again on each wake-up: that is how rclpy resumes it), and the main thread
    waits up to ``HANDOVER_WAIT_S`` for a worker to start it."""

    def __init__(self, num_threads: int | None = None, *, context=None) -> None:
        super().__init__(num_threads, context=context)
        # task -> (the pool's future of its last hand-over, set once a worker started it)
        self._handed_over: dict = {}

    def _spin_once_impl(self, timeout_sec=None, wait_condition=lambda: False) -> None:
        try:
            handler, _, _ = self.wait_for_ready_callbacks(timeout_sec, None, wait_condition)
        except (ExternalShutdownException, ShutdownException, TimeoutException,
                ConditionReachedException):  # fmt: skip
            handler = None
        if handler is not None:
            last = self._handed_over.get(handler)
            if last is None or last[0].done():
                started = threading.Event()
                self._handed_over[handler] = (self._executor.submit(_run_started, handler,
                                                                    started), started)
            else:  # still queued: every worker is busy; let one finish instead of spinning
                started = last[1]
            started.wait(HANDOVER_WAIT_S)
        for task in [t for t in self._handed_over if t.done()]:
            del self._handed_over[task]
            task.result()  # a callback's exception ends the spin, as in the base class


def _run_started(task, started: threading.Event) -> None:
    started.set()
    task()


def wait_idle(node: Node, attribute: str = "busy", timeout_s: float = 5.0) -> None:
    """Let a request in progress finish (the node holds ``node.<attribute>``, a Lock, while
    serving): rclpy's MultiThreadedExecutor.shutdown does not wait for running callbacks, and
    a callback whose publisher or client is destroyed under it raises."""
    lock = getattr(node, attribute, None)
    if lock is not None and lock.acquire(timeout=timeout_s):
        lock.release()


def spin_node(make_node: Callable[[], Node], name: str, ready_line: str, *,
              start_errors: tuple[type[BaseException], ...] = (ValueError,),
              threads: int | Callable[[Node], int] = 2,
              before_stop: Callable[[Node], None] | None = wait_idle,
              argv: list[str] | None = None) -> int:  # fmt: skip
    """Run one node process to its end; the exit status (0, or 2 for bad parameters)."""
    faulthandler.enable()
    loopback_only()
    rclpy.init(args=sys.argv if argv is None else argv)
    node = None
    executor = None
    try:
        try:
            node = make_node()
        except (*start_errors, ParameterException) as exc:  # e.g. a parameter of wrong type
            print(f"{name}: cannot start: {exc}", file=sys.stderr, flush=True)
            return EXIT_BAD_PARAMETERS
        if not isinstance(node, ManagedNode):
            warm_up = getattr(node, "warm_up", None)
            if warm_up is not None:
                warm_up()
        executor = SubmitOnceExecutor(threads(node) if callable(threads) else threads)
        executor.add_node(node)
        start_managed(node, ready_line)
        spin_until_shutdown(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if not ended_by_shutdown(name, exc):
            raise
    finally:
        if node is not None and before_stop is not None:
            before_stop(node)
        callbacks_done = True
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
            callbacks_done = stop_thread_pool(executor)
        if node is not None and callbacks_done:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def spin_until_shutdown(executor: SubmitOnceExecutor, poll_s: float = SPIN_POLL_S) -> None:
    """``executor.spin()`` with every wait bounded to ``poll_s``, until the context is shut down.

    ``spin()`` waits without a timeout, and a node stops only when something wakes that wait:
    rclpy's SIGINT handler does (its guard condition), and the main thread then raises the
    pending KeyboardInterrupt. Nodes have been seen to hang after SIGINT with their main thread
    in that wait (not reproduced, cause unknown). A bounded wait
    returns to Python every ``poll_s``, where a pending KeyboardInterrupt is raised and a dead
    context ends the loop, so a lost wake-up cannot keep a node alive; an idle node pays one
    empty wake-up per ``poll_s``."""
    context = executor.context
    while context.ok():
        executor.spin_once(timeout_sec=poll_s)


def ended_by_shutdown(name: str, exc: Exception) -> bool:
    """Whether ``exc`` is rclpy's shutdown race rather than a failure (then say so on stderr).

    rclpy's signal handler shuts the context down from another thread. When that lands between
    the executor's ``ok()`` check and its wait, rcl raises on the dead context ("failed to
    create timer" for the wait's timeout, or "failed to initialize wait set": "the given
    context is not valid"), and so can a callback that was publishing; the process was told to
    stop, so it stops normally. With the context still live, the exception is a real failure
    and the caller re-raises it."""
    if rclpy.ok():
        return False
    print(f"{name}: stopped during shutdown ({type(exc).__name__}: {exc})", file=sys.stderr,
          flush=True)  # fmt: skip
    return True


def stop_thread_pool(executor: MultiThreadedExecutor,
                     timeout_s: float = POOL_JOIN_TIMEOUT_S) -> bool:  # fmt: skip
    """Stop the executor's worker pool (queued callbacks dropped) and join its threads for at
    most ``timeout_s``; True when none is still running a callback."""
    pool = getattr(executor, "_executor", None)  # rclpy keeps its ThreadPoolExecutor private
    if pool is None:
        return True
    pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + timeout_s
    for thread in list(getattr(pool, "_threads", ())):
        thread.join(max(0.0, deadline - time.monotonic()))
    return not any(t.is_alive() for t in getattr(pool, "_threads", ()))


def exit_process(code: int) -> None:
    """End a node process with ``code`` after :func:`spin_node` shut everything down: flush
    the standard streams, then ``os._exit`` (no interpreter finalisation; module docstring)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
