"""The launcher's node table and config/graph.yaml against what the nodes declare.

``config/graph.yaml`` repeats every node's parameter defaults: a name a node does not declare
is silently ignored by ROS, and a value of the wrong type (``1`` for a double) makes the node
fail at start, and a value other than the default silently overrides a default changed in
the code. All three are checked against each node module's ``PARAMETERS`` table, read in a
process with the ROS environment (the node modules import rclpy).
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

from bidex.launcher import (
    DEFAULT_CONFIG,
    DEFAULT_NODES,
    NODE_MODULES,
    LaunchError,
    _resolve_config,
    launch,
    node_argv,
)
from bidex.ros_env import INSTALL, ROOT


def test_every_node_module_exists_and_the_default_graph_is_the_whole_graph():
    for name, module in NODE_MODULES.items():
        assert importlib.util.find_spec(module) is not None, (name, module)
    assert set(DEFAULT_NODES) == {"sim", "perception", "affordance", "refine", "ik_filter",
                                  "executor"}  # fmt: skip
    assert set(DEFAULT_NODES) <= set(NODE_MODULES)


def test_node_argv_names_the_node_and_passes_parameters():
    argv = node_argv("executor", "config/graph.yaml", {"refine_timeout_s": 5.0, "x": True})
    assert argv[1:3] == ["-m", "bidex_arm_ik.executor_node"]
    assert argv[3:6] == ["--ros-args", "-r", "__node:=executor"]
    assert "refine_timeout_s:=5.0" in argv and "x:=true" in argv


def test_bad_launch_requests_fail_with_a_reason():
    with pytest.raises(LaunchError, match="unknown nodes"):
        launch(["sim", "planner"])
    with pytest.raises(LaunchError, match="listed twice"):
        launch(["sim", "sim"])
    with pytest.raises(LaunchError, match="not launched"):
        launch(["sim"], parameters={"refine": {"steps": 1}})
    with pytest.raises(LaunchError, match="not found"):
        _resolve_config("config/nope.yaml")


DUMP = """
import importlib, json, sys
from bidex_common.ros_node import LIFECYCLE_PARAMETERS  # every node is a managed one
out = {}
for name, module in json.loads(sys.argv[1]).items():
    params = {**importlib.import_module(module).PARAMETERS, **LIFECYCLE_PARAMETERS}
    out[name] = {k: [type(v[0]).__name__, v[0]] for k, v in params.items()}
print(json.dumps(out))
"""


#: graph.yaml values that deliberately differ from the node's default (the graph runs six
#: processes on two cores; a node started alone keeps its own default)
GRAPH_OVERRIDES = {("sim", "camera_rate_hz"), ("perception", "max_rate_hz")}


@pytest.mark.skipif(not INSTALL.is_dir(), reason="ros_ws/install does not exist: run "
                    "`bash scripts/setup_ros.sh .venv` first")  # fmt: skip
def test_graph_yaml_sets_only_declared_parameters_with_their_types_and_defaults():
    from bidex.ros_env import ros_env

    proc = subprocess.run([sys.executable, "-c", DUMP, json.dumps(NODE_MODULES)],
                          env=ros_env(0), cwd=ROOT, capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    declared = json.loads(proc.stdout.strip().splitlines()[-1])
    config = yaml.safe_load((ROOT / DEFAULT_CONFIG).read_text())
    assert set(config) == set(NODE_MODULES), "graph.yaml has a section per node"
    for node, section in config.items():
        params = section["ros__parameters"]
        unknown = set(params) - set(declared[node])
        assert not unknown, f"graph.yaml sets undeclared {node} parameters {sorted(unknown)}"
        missing = set(declared[node]) - set(params)
        assert not missing, f"graph.yaml lacks {node} parameters {sorted(missing)}"
        for k, v in params.items():
            kind, default = declared[node][k]
            assert type(v).__name__ == kind, (node, k, v, kind)
            # the file documents the defaults; a value that differs silently overrides a
            # default changed in the code (the executor ran with an old squeeze_rad this way)
            if (node, k) in GRAPH_OVERRIDES:
                assert v != default, f"{node}.{k} is no longer an override: drop it from the list"
                continue
            assert v == pytest.approx(default) if kind == "float" else v == default, (
                f"graph.yaml {node}.{k} = {v!r}, the node's default is {default!r}")


@pytest.mark.skipif(not INSTALL.is_dir(), reason="ros_ws/install does not exist: run "
                    "`bash scripts/setup_ros.sh .venv` first")  # fmt: skip
def test_the_clients_grasp_timeout_outlasts_the_executors_steps():
    """A client that gave up before the executor would report its own timeout, not the
    executor's reason for the failed step."""
    config = yaml.safe_load((ROOT / DEFAULT_CONFIG).read_text())
    params = config["executor"]["ros__parameters"]
    steps = sum(v for k, v in params.items()
                if k.endswith("_timeout_s") and k != "joint_state_timeout_s")
    steps += params["cancel_wait_s"] + params["settle_after_spawn_s"]
    # each awaited server may take service_wait_s to show up: spawn, affordance, refine,
    # ik_filter and the execution action
    steps += 5 * params["service_wait_s"]
    from bidex.client import GRASP_TIMEOUT_S

    assert steps > 450.0  # every step's timeout was counted
    assert GRASP_TIMEOUT_S > steps + 30.0, (GRASP_TIMEOUT_S, steps)  # + polling and a plan


def test_domain_ids_stay_apart_and_in_the_linux_safe_range():
    """Each ROS test module has a range of its own below the commands' range, and all ids
    are <= 101 (above, DDS ports can fall into Linux's ephemeral port range)."""
    from ros_harness import DOMAIN_OFFSETS, DOMAIN_RANGES, DOMAIN_SPREAD, domain_id

    from bidex.graph_cmds import free_domain_id

    ranges = sorted((o, o + DOMAIN_RANGES.get(m, 1) * DOMAIN_SPREAD - 1)
                    for m, o in DOMAIN_OFFSETS.items())  # fmt: skip
    assert ranges[0][0] >= 1  # 0 is the users' default domain
    for (_, hi), (lo, _) in zip(ranges, ranges[1:], strict=False):
        assert hi < lo, ranges
    assert ranges[-1][1] < 74 <= free_domain_id() <= 101
    assert set(DOMAIN_RANGES) <= set(DOMAIN_OFFSETS)
    second, first = domain_id("test_refine_node", 1), DOMAIN_OFFSETS["test_refine_node"]
    assert first + DOMAIN_SPREAD <= second < DOMAIN_OFFSETS["test_ik_filter_node"]
    with pytest.raises(ValueError, match="1 domain range"):
        domain_id("test_ik_filter_node", 1)
    used = {p.stem for p in (ROOT / "tests").glob("test_*.py")
            if "domain_id(" in p.read_text() and p.stem != "test_launcher"}  # fmt: skip
    assert used == set(DOMAIN_OFFSETS), used ^ set(DOMAIN_OFFSETS)


_HOLD_A_SLOT = """
import sys
from bidex.ros_env import claim_slot
print(claim_slot(sys.argv[1], int(sys.argv[2])), flush=True)
sys.stdin.read()  # hold it until the test closes our stdin
"""


def test_processes_running_at_once_claim_different_domain_slots():
    """Two test sessions (or two `bidex bench graph`) at once must not share a ROS domain,
    whatever their pids; a slot is free again once its holder has exited."""
    import uuid

    group = f"test_{uuid.uuid4().hex[:8]}"

    def holder(slots: int) -> tuple[subprocess.Popen, int]:
        proc = subprocess.Popen([sys.executable, "-c", _HOLD_A_SLOT, group, str(slots)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                text=True)  # fmt: skip
        return proc, int(proc.stdout.readline())

    procs = [holder(3) for _ in range(3)]
    try:
        assert sorted(slot for _, slot in procs) == [0, 1, 2]
        first, first_slot = procs.pop(0)
        first.stdin.close()
        first.wait(timeout=30)
        again, again_slot = holder(3)
        procs.append((again, again_slot))
        assert again_slot == first_slot
    finally:
        for proc, _ in procs:
            proc.stdin.close()
            proc.wait(timeout=30)
        for path in Path(tempfile.gettempdir()).glob(f"bidex_slot_{group}_*.lock"):
            path.unlink()


def test_bidex_launch_respawns_dead_nodes_by_default():
    """For deployment the default keeps the graph alive; --no-respawn is the opt-out."""
    import argparse

    from bidex.launcher import add_arguments

    parser = add_arguments(argparse.ArgumentParser())
    assert parser.parse_args([]).respawn is True
    assert parser.parse_args(["--no-respawn"]).respawn is False
    assert parser.parse_args(["--respawn"]).respawn is True


def test_a_namespace_is_checked_and_the_config_is_keyed_by_full_node_names():
    from bidex.launcher import check_namespace, namespaced_config, node_argv

    assert check_namespace("rig") == "/rig" and check_namespace("/lab/rig_2/") == "/lab/rig_2"
    for bad in ("/2rig", "/a b", "/rig/-x"):
        with pytest.raises(LaunchError, match="not a ROS namespace"):
            check_namespace(bad)
    cfg = yaml.safe_load(namespaced_config(_resolve_config(DEFAULT_CONFIG), "/rig").read_text())
    assert set(cfg) == {f"/rig/{n}" for n in NODE_MODULES}
    assert cfg["/rig/sim"] == yaml.safe_load((ROOT / DEFAULT_CONFIG).read_text())["sim"]
    assert node_argv("sim", None, namespace="/rig")[-2:] == ["-r", "__ns:=/rig"]
