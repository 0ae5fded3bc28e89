"""The Python launcher of the ROS 2 graph (launch / launch_ros are not available as wheels).

>>> from bidex.launcher import launch                          # doctest: +SKIP
>>> with launch(["sim", "perception"], domain_id=42) as graph:  # doctest: +SKIP
...     graph.wait_ready(60)
...     ...                                 # talk to it, e.g. with bidex.client

Every node runs as its own process, ``python -m <module> --ros-args -r __node:=<name>
--params-file <config> [-p name:=value ...]``, in the environment of :func:`bidex.ros_env.ros_env`
(the interface install tree, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, the domain id), in
its own process group, with stdout and stderr merged and every line prefixed ``[name]``.

- :meth:`Graph.wait_ready` waits until every node printed its ``BIDEX_READY <name>`` line
  (printed once its publishers, subscriptions and services exist and it is warmed up).
- ``respawn=True`` restarts a node that exits (after ``respawn_delay`` seconds, doubling up to
  30 s while it keeps dying within 10 s of its start). The default delay outlasts the DDS
  lease (:data:`bidex.ros_env.LEASE_S`): by then every peer has dropped the dead process, so a
  client never sees the new server and its dead predecessor at once (a request that goes to
  the dead one only is lost).
- :meth:`Graph.shutdown` sends SIGINT to every node, then SIGTERM, then SIGKILL to whatever is
  left of each process group, so nothing is orphaned; it also runs at interpreter exit
  (atexit), and each child gets SIGTERM from the kernel if the launcher dies abruptly
  (``PR_SET_PDEATHSIG``; every child is started from the graph's supervisor thread, which
  lives until shutdown).

``bidex launch`` is :func:`main`: it launches, waits for readiness, and runs until Ctrl-C;
it respawns dead nodes unless given ``--no-respawn``. (:func:`launch` itself respawns only
when asked: tests and benches decide.) The ROS environment gives every node the
loopback-only Fast DDS profile (:mod:`bidex.ros_env`).
"""

from __future__ import annotations

import argparse
import atexit
import collections
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from bidex.paths import ROOT, repo_path
from bidex.ros_env import LEASE_S, content_named_file, remove_stale_shm, ros_env
from bidex_common.processes import die_with_parent

#: node name -> Python module run with ``python -m``
NODE_MODULES: dict[str, str] = {
    "sim": "bidex_sim_bridge.node",
    "perception": "bidex_perception.node",
    "affordance": "bidex_affordance.node",
    "refine": "bidex_refine.node",
    "ik_filter": "bidex_arm_ik.ik_filter_node",
    "executor": "bidex_arm_ik.executor_node",
}
#: the whole grasp graph (README, "The grasp graph")
DEFAULT_NODES = ("sim", "perception", "affordance", "refine", "ik_filter", "executor")
DEFAULT_CONFIG = "config/graph.yaml"
READY_PREFIX = "BIDEX_READY"
#: the longest shutdown waits, after SIGKILL, for what a node started to be reaped
GROUP_EXIT_WAIT_S = 2.0


class LaunchError(RuntimeError):
    """A node could not be started or did not become ready (the message says why)."""


def _param_arg(name: str, value) -> str:
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = value if value else '""'
    else:
        text = repr(value) if isinstance(value, float) else str(value)
    return f"{name}:={text}"


@dataclass
class NodeProcess:
    """One node and its current process (a respawn replaces ``proc``)."""

    name: str
    module: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    generation: int = 0  # how many times it was started
    ready: bool = False
    started_at: float = 0.0
    ready_at: float | None = None
    exits: list[int] = field(default_factory=list)  # return codes of earlier processes
    lines: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    next_start: float | None = None
    delay: float = 1.0

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


class Graph:
    """Handle of a launched graph; see the module docstring."""

    def __init__(self, nodes: list[NodeProcess], env: dict[str, str], domain_id: int,
                 respawn: bool, respawn_delay: float, log_prefix: bool,
                 sink: Callable[[str], None], cwd: Path) -> None:  # fmt: skip
        self.nodes = {n.name: n for n in nodes}
        self.env, self.domain_id = env, domain_id
        self.respawn, self.respawn_delay = respawn, float(respawn_delay)
        self.log_prefix, self._sink, self.cwd = log_prefix, sink, cwd
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._stopping = threading.Event()
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        self._readers: list[threading.Thread] = []
        self._codes: dict[str, int | None] | None = None
        self._shutdown_timeout = 10.0
        self._clean_shm()  # what earlier runs left
        self.launched_at = time.monotonic()
        self._supervisor = threading.Thread(target=self._supervise, name="bidex-launcher",
                                            daemon=True)  # fmt: skip
        self._supervisor.start()
        self._started.wait()
        if self._start_error is not None:
            self.shutdown()
            raise LaunchError(f"cannot start the graph: {self._start_error}")
        atexit.register(self.shutdown)

    # ------------------------------------------------------------------ processes
    def _log(self, name: str, line: str) -> None:
        text = f"[{name}] {line}" if self.log_prefix else line
        try:
            self._sink(text)
        except Exception:  # noqa: BLE001 - a closed sink must not kill the reader thread
            pass

    def _spawn(self, node: NodeProcess) -> None:
        node.generation += 1
        node.ready, node.ready_at, node.next_start = False, None, None
        node.started_at = time.monotonic()
        node.proc = subprocess.Popen(
            node.argv, env=self.env, cwd=self.cwd, stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            errors="replace", start_new_session=True, preexec_fn=die_with_parent,
        )  # fmt: skip
        self._log("launcher", f"started {node.name} (pid {node.proc.pid}, "
                              f"start {node.generation})")  # fmt: skip
        t = threading.Thread(target=self._read, args=(node, node.proc, node.generation),
                             name=f"bidex-log-{node.name}", daemon=True)  # fmt: skip
        t.start()
        self._readers.append(t)

    def _read(self, node: NodeProcess, proc: subprocess.Popen, generation: int) -> None:
        ready_line = f"{READY_PREFIX} {node.name}"
        for raw in proc.stdout:
            line = raw.rstrip("\n")
            with self._lock:
                node.lines.append(line)
                if line.strip() == ready_line and node.generation == generation:
                    node.ready, node.ready_at = True, time.monotonic()
                    self._changed.notify_all()
            self._log(node.name, line)
        proc.stdout.close()

    def _supervise(self) -> None:
        try:
            with self._lock:
                for node in self.nodes.values():
                    self._spawn(node)
        except BaseException as exc:  # noqa: BLE001 - reported by __init__
            self._start_error = exc
            self._started.set()
            return
        self._started.set()
        try:
            while not self._stopping.wait(0.1):
                with self._lock:
                    for node in self.nodes.values():
                        self._check(node, time.monotonic())
        finally:
            # The children die with this thread (PR_SET_PDEATHSIG): stop them in order here.
            self._codes = self._terminate(self._shutdown_timeout)

    def _check(self, node: NodeProcess, now: float) -> None:
        """Notice an exit; respawn when due (called with the lock held)."""
        if node.proc is not None and node.next_start is None:
            rc = node.proc.poll()
            if rc is None:
                return
            node.exits.append(rc)
            node.ready = False
            self._changed.notify_all()
            if not self.respawn:
                self._log("launcher", f"{node.name} exited with code {rc}")
                node.next_start = float("inf")
                return
            crash_loop = now - node.started_at < 10.0 and node.generation > 1
            node.delay = min(30.0, node.delay * 2) if crash_loop else self.respawn_delay
            node.next_start = now + node.delay
            self._log("launcher", f"{node.name} exited with code {rc}; respawning in "
                                  f"{node.delay:.1f} s")  # fmt: skip
        elif node.next_start is not None and now >= node.next_start:
            self._clean_shm()  # the dead process's shared memory
            try:
                self._spawn(node)
            except OSError as exc:
                self._log("launcher", f"cannot respawn {node.name}: {exc}")
                node.next_start = now + 5.0

    # ------------------------------------------------------------------ queries
    def pid(self, name: str) -> int | None:
        """The pid of ``name``'s current process (None before it started)."""
        return self.nodes[name].pid

    def pids(self) -> dict[str, int | None]:
        return {n: node.pid for n, node in self.nodes.items()}

    def is_alive(self, name: str) -> bool:
        return self.nodes[name].alive()

    def starts(self, name: str) -> int:
        """How many times ``name`` was started (1 + respawns)."""
        return self.nodes[name].generation

    def output(self, name: str) -> list[str]:
        """The last 200 output lines of ``name`` (all its processes)."""
        with self._lock:
            return list(self.nodes[name].lines)

    def is_ready(self, names: Iterable[str] | None = None) -> bool:
        with self._lock:
            return all(self.nodes[n].ready and self.nodes[n].alive()
                       for n in (names or self.nodes))  # fmt: skip

    def wait_ready(self, timeout: float = 60.0, names: Iterable[str] | None = None) -> float:
        """Block until every node (or ``names``) printed its ready line; returns the seconds
        since launch. Raises :class:`LaunchError` on timeout, or when a node died and will
        not be respawned, with the node's last output lines."""
        names = list(names or self.nodes)
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                if self.is_ready(names):
                    return time.monotonic() - self.launched_at
                dead = [n for n in names if self.nodes[n].next_start == float("inf")]
                if dead:
                    raise LaunchError(self._why(dead, "exited before it was ready"))
                left = deadline - time.monotonic()
                if left <= 0:
                    late = [n for n in names if not self.nodes[n].ready]
                    raise LaunchError(self._why(late, f"not ready after {timeout:.0f} s"))
                self._changed.wait(min(left, 0.5))

    def _why(self, names: list[str], what: str) -> str:
        parts = []
        for n in names:
            tail = "\n    ".join(list(self.nodes[n].lines)[-15:]) or "(no output)"
            parts.append(f"{n} {what}; last output:\n    {tail}")
        return "\n".join(parts)

    # ------------------------------------------------------------------ shutdown
    def shutdown(self, timeout: float = 10.0) -> dict[str, int | None]:
        """Stop every node: SIGINT, then SIGTERM after ``timeout / 2`` s, then SIGKILL of the
        whole process group. Idempotent. Returns each node's last return code."""
        self._shutdown_timeout = float(timeout)
        self._stopping.set()
        if threading.current_thread() is not self._supervisor:
            self._supervisor.join(timeout=timeout + 10.0)
        if self._codes is None:  # the supervisor did not get to it (or never started)
            self._codes = self._terminate(timeout)
        for t in self._readers:
            t.join(timeout=2.0)
        try:
            atexit.unregister(self.shutdown)
        except Exception:  # noqa: BLE001
            pass
        return dict(self._codes)

    def _terminate(self, timeout: float) -> dict[str, int | None]:
        with self._lock:
            procs = [(n.name, n.proc) for n in self.nodes.values() if n.proc is not None]
        for sig, wait in ((signal.SIGINT, timeout / 2), (signal.SIGTERM, timeout / 2),
                          (signal.SIGKILL, 5.0)):  # fmt: skip
            live = [p for _, p in procs if p.poll() is None]
            if not live:
                break
            if sig != signal.SIGINT:
                self._log("launcher", f"{signal.Signals(sig).name} to pids "
                                      f"{[p.pid for p in live]}")  # fmt: skip
            for p in live:
                _signal_group(p.pid, sig)
            deadline = time.monotonic() + wait
            for p in live:
                try:
                    p.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        for _, p in procs:  # anything the nodes started themselves
            _signal_group(p.pid, signal.SIGKILL)
        # a killed child of a node (a mesh-loading worker, multiprocessing's resource
        # tracker) is gone only once reaped: shutdown returns with the groups empty
        deadline = time.monotonic() + GROUP_EXIT_WAIT_S
        for _, p in procs:
            while _group_alive(p.pid) and time.monotonic() < deadline:
                time.sleep(0.02)
        self._clean_shm()
        return {name: p.returncode for name, p in procs}

    def _clean_shm(self) -> None:
        """Free the shared memory that dead processes left (even a clean shutdown leaves each
        node's 17 MB segment): :func:`bidex.ros_env.remove_stale_shm`."""
        try:
            files, size = remove_stale_shm()
        except OSError as exc:
            self._log("launcher", f"cannot clean /dev/shm: {exc}")
            return
        if files:
            self._log("launcher", f"removed {files} shared-memory files of dead processes "
                                  f"({size / 1e6:.0f} MB)")  # fmt: skip

    def __enter__(self) -> Graph:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def node_argv(name: str, config: str | Path | None, parameters: Mapping | None = None,
              python: str = sys.executable, namespace: str = "") -> list[str]:  # fmt: skip
    """The command line of node ``name`` (in ``namespace``, "" = the root)."""
    if name not in NODE_MODULES:
        raise LaunchError(f"unknown node {name!r}; known: {', '.join(NODE_MODULES)}")
    argv = [python, "-m", NODE_MODULES[name], "--ros-args", "-r", f"__node:={name}"]
    if namespace:
        argv += ["-r", f"__ns:={check_namespace(namespace)}"]
    if config:
        argv += ["--params-file", str(config)]
    for k, v in (parameters or {}).items():
        argv += ["-p", _param_arg(k, v)]
    return argv


def check_namespace(namespace: str) -> str:
    """``namespace`` as ROS accepts it ("/rig", "/lab/rig_2"), or LaunchError saying why."""
    ns = "/" + str(namespace).strip().strip("/")
    if not _NAMESPACE.fullmatch(ns):
        raise LaunchError(f"namespace {namespace!r} is not a ROS namespace (tokens of letters, "
                          "digits and _, not starting with a digit, joined by /)")
    return ns


_NAMESPACE = re.compile(r"(/[A-Za-z_][A-Za-z0-9_]*)+")


def namespaced_config(config: Path, namespace: str) -> Path:
    """``config`` with its node sections keyed by the nodes' full names in ``namespace``: a
    parameter file's plain ``executor:`` key matches only the node ``/executor``."""
    import yaml

    data = yaml.safe_load(config.read_text())
    out = {(k if str(k).startswith("/") else f"{namespace}/{k}"): v for k, v in data.items()}
    return content_named_file("bidex_params", ".yaml", yaml.safe_dump(out, sort_keys=False))


def _resolve_config(config: str | Path | None) -> Path | None:
    if not config:
        return None
    p = repo_path(config)
    if not p.is_file():
        raise LaunchError(f"config file {config} not found")
    import yaml

    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise LaunchError(f"{p}: not valid YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise LaunchError(f"{p}: expected `node: {{ros__parameters: {{...}}}}` sections")
    return p.resolve()


#: seconds before a dead node is started again (see the module docstring)
RESPAWN_DELAY_S = LEASE_S + 1.0


def launch(
    nodes: Iterable[str] = DEFAULT_NODES,
    domain_id: int | None = None,
    config: str | Path | None = DEFAULT_CONFIG,
    respawn: bool = False,
    log_prefix: bool = True,
    *,
    parameters: Mapping[str, Mapping] | None = None,
    respawn_delay: float = RESPAWN_DELAY_S,
    log: Callable[[str], None] | None = None,
    env: Mapping[str, str] | None = None,
    cwd: str | Path = ROOT,
    namespace: str = "",
    controllers: str | Path = "",
) -> Graph:
    """Start ``nodes`` (names of :data:`NODE_MODULES`), each as its own process.

    ``domain_id``: ROS_DOMAIN_ID of the graph (default: the inherited one, else 0).
    ``config``: ROS parameter file passed to every node (None: the nodes' defaults).
    ``parameters``: per-node overrides, ``{"sim": {"camera_rate_hz": 2.0}}``.
    ``log``: where the (prefixed) output lines go (default: print to stdout).
    ``env``: the base environment (default ``os.environ``); see :func:`bidex.ros_env.ros_env`.
    ``namespace``: every node in it ("/rig": ``/rig/joint_states``, ``/rig/bidex/grasp``, ...;
    the config's sections apply there); "" = the root.
    ``controllers``: a rig's trajectory controllers file (:mod:`bidex_common.controllers`),
    given to every node that commands or reads joints (:data:`CONTROLLER_NODES`); checked
    here, so a bad file fails the launch instead of every node's start.
    """
    names = [str(n).strip() for n in nodes if str(n).strip()]
    if not names:
        raise LaunchError("no nodes to launch")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise LaunchError(f"nodes listed twice: {dup}")
    unknown = [n for n in names if n not in NODE_MODULES]
    if unknown:
        raise LaunchError(f"unknown nodes {unknown}; known: {', '.join(NODE_MODULES)}")
    extra = set(parameters or {}) - set(names)
    if extra:
        raise LaunchError(f"parameters for nodes that are not launched: {sorted(extra)}")
    if controllers:
        parameters = _with_controllers(names, parameters, controllers)
    cfg = _resolve_config(config)
    ns = check_namespace(namespace) if str(namespace).strip("/ ") else ""
    if cfg is not None and ns:
        cfg = namespaced_config(cfg, ns)
    child_env = ros_env(domain_id, base_env=env)
    procs = [NodeProcess(n, NODE_MODULES[n], node_argv(n, cfg, (parameters or {}).get(n),
                                                       namespace=ns),
                         delay=respawn_delay) for n in names]  # fmt: skip
    sink = log or _print_line
    return Graph(procs, child_env, int(child_env["ROS_DOMAIN_ID"]), respawn, respawn_delay,
                 log_prefix, sink, Path(cwd))  # fmt: skip


#: the nodes that command the arms and hands or read their joint states by name
CONTROLLER_NODES = ("sim", "perception", "executor")


def _with_controllers(names: list[str], parameters: Mapping[str, Mapping] | None,
                      controllers: str | Path) -> dict[str, dict]:  # fmt: skip
    from bidex_common.controllers import ControllerConfigError, load_controllers

    path = repo_path(controllers)
    try:
        load_controllers(path)
    except ControllerConfigError as exc:
        raise LaunchError(str(exc)) from None
    out = {k: dict(v) for k, v in (parameters or {}).items()}
    for n in CONTROLLER_NODES:
        if n in names:
            out.setdefault(n, {})["controllers_file"] = str(path.resolve())
    return out


_print_lock = threading.Lock()


def _print_line(text: str) -> None:
    with _print_lock:
        sys.stdout.write(text + "\n")
        sys.stdout.flush()


# ---------------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``bidex launch`` options (shared by :func:`main` and bidex/cli.py)."""
    p.add_argument("--nodes", default=",".join(DEFAULT_NODES),
                   help=f"comma-separated nodes to start (known: {', '.join(NODE_MODULES)})")
    p.add_argument("--domain-id", type=int, default=None,
                   help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else 0)")
    p.add_argument("--config", default=DEFAULT_CONFIG, help="ROS parameter file for the nodes")
    p.add_argument("--namespace", default="",
                   help="put every node in this namespace (e.g. /rig: /rig/bidex/grasp); "
                        "clients name it too (BidexClient(namespace=...))")
    p.add_argument("--controllers", default="",
                   help="a rig's trajectory controllers (YAML: topic, joints and joint names "
                        "per arm and hand controller; bidex_common/controllers.py): the "
                        "executor commands them, the sim follows them")
    p.add_argument("--respawn", action=argparse.BooleanOptionalAction, default=True,
                   help="restart a node that exits (the default, so the graph stays up: a "
                        "request in flight when its node dies fails with a reason, the next "
                        "one is served by the new process); --no-respawn leaves it down")
    p.add_argument("--ready-timeout", type=float, default=120.0,
                   help="seconds to wait for every node to report ready")
    return p


def run(args: argparse.Namespace) -> int:
    """Launch, wait until ready, run until Ctrl-C (or SIGTERM, or every node exited)."""
    stop = threading.Event()

    def _on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    graph = None
    try:
        graph = launch([n for n in args.nodes.split(",") if n.strip()], args.domain_id,
                       args.config, args.respawn,
                       namespace=getattr(args, "namespace", ""),
                       controllers=getattr(args, "controllers", ""))  # fmt: skip
        t0 = time.monotonic()
        while not graph.is_ready():
            if stop.wait(0.2):
                return 130
            dead = [n for n, node in graph.nodes.items() if node.next_start == float("inf")]
            if dead or time.monotonic() - t0 > args.ready_timeout:
                graph.wait_ready(0.0)  # raises with the late or dead nodes' output
        where = f", namespace {args.namespace}" if getattr(args, "namespace", "") else ""
        _print_line(f"[launcher] graph ready in {time.monotonic() - graph.launched_at:.1f} s "
                    f"(ROS_DOMAIN_ID={graph.domain_id}{where}, pids {graph.pids()}); Ctrl-C "
                    "to stop")
        while not stop.wait(0.5):
            if not args.respawn and not any(n.alive() for n in graph.nodes.values()):
                _print_line("[launcher] every node exited")
                return 1
        return 0
    except LaunchError as exc:
        _print_line(f"[launcher] error: {exc}")
        return 1
    finally:
        if graph is not None:
            _print_line("[launcher] shutting down")
            codes = graph.shutdown()
            _print_line(f"[launcher] stopped: {codes}")
        for s, h in old.items():
            signal.signal(s, h)


def main(argv: list[str] | None = None) -> int:
    """``bidex launch [--nodes sim,perception] [--domain-id N] [--config FILE]
    [--no-respawn]``."""
    parser = add_arguments(argparse.ArgumentParser(prog="bidex launch",
                                                   description=__doc__.split("\n")[0]))
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
