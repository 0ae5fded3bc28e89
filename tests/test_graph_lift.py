"""`make demo`'s pipeline lifts an object: the whole graph (sim, perception, affordance,
refine, ik_filter, executor) started by bidex.launcher as real processes over real Fast DDS,
at its shipped parameters (config/graph.yaml) and with the shipped affordance checkpoint, and
full grasp requests from client processes (bidex.client, ``/bidex/grasp`` with execute):
spawn -> cloud -> affordance keypoints -> refinement (the refine node's default budget) -> IK
filter -> plan -> pre-grasp, approach, close, lift, hold. Success is the executor's, from the
simulator's ground truth: lifted >= 10 cm and still held after the hold.

A single grasp attempt holds or not like a real one does: the graph's default method
(`ours-reach`, bidex.graph_bench.DEMO_METHOD) lifted bucket/000 with 9 of the 10 seeds 0-9,
the demo's seed 0 among them (`bidex bench graph --seeds 0-9 --graph-method ours-reach`,
docs/results.md). The graph is not deterministic for a seed: which camera frame the request's
cloud comes from, and the real-time execution on a loaded machine, vary. So the test sends the
requests of seeds 0 (the demo's), 1 and 2, reports each seed's outcome, and fails when none
lifts and holds; that the demo's own seed lifts is reported, not asserted.

Skipped only when ros_ws/install does not exist.
"""

from __future__ import annotations

import json

from ros_harness import domain_id, needs_ros_build

from bidex.graph_bench import DEMO_METHOD
from bidex.graph_cmds import (
    CHECKPOINT,
    DEMO_OBJECT,
    DEMO_SEED,
    GraphRequest,
    requests_through_graph,
)
from bidex.paths import repo_path

pytestmark = needs_ros_build

DOMAIN = domain_id("test_graph_lift")
LIFT_OBJECT = DEMO_OBJECT  # bucket/000, a seen instance (training split)
SEEDS = (DEMO_SEED, 1, 2)  # the demo's request first
EXECUTED_PHASES = ("pre-grasp", "approach", "close", "lift", "hold")


def test_a_full_grasp_request_lifts_a_seen_object_and_holds_it():
    assert repo_path(CHECKPOINT).is_file(), "the shipped affordance checkpoint is missing"
    lines: list[str] = []
    run = requests_through_graph(
        [GraphRequest(LIFT_OBJECT, DEMO_METHOD, seed=s) for s in SEEDS], domain_id=DOMAIN,
        ready_timeout=180.0, request_timeout=240.0, log=lines.append)  # fmt: skip
    tried = [{"seed": s, "success": a.get("success"), "reason": a.get("reason", ""),
              "lift_height_m": a.get("lift_height_m"), "timings": a.get("timings", {})}
             for s, a in zip(SEEDS, run.answers, strict=False)]  # fmt: skip
    print("\nfull grasp requests: " + json.dumps(
        {"ready_s": round(run.ready_s, 1), "client_s": [round(t, 1) for t in run.client_s],
         "requests": tried, "peak_rss_mb": run.rss.get("peak_total_mb")}, indent=1))  # fmt: skip
    if run.exits_after:  # seen once in five runs, after a lifting answer: not this test's claim
        notable = [ln for ln in lines if ln.startswith("[launcher]") or "ERROR" in ln
                   or "Traceback" in ln or "Error" in ln]  # fmt: skip
        print("a node exited after the last answer:\n" + "\n".join(notable[-60:]))
    assert run.node_exits == [], "a node died during the requests:\n" + "\n".join(lines[-80:])
    for t in tried:
        print(f"seed {t['seed']}: " + ("lifted and held" if t["success"] else t["reason"]))
    assert len(tried) == len(SEEDS), tried
    lifted = [t for t in tried if t["success"]]
    assert lifted, "no request lifted the object: " + "; ".join(
        f"seed {t['seed']}: {t['reason']}" for t in tried)
    won = lifted[0]
    assert won["lift_height_m"] >= 0.10
    for phase in ("perception", "affordance", "refine", "ik", *EXECUTED_PHASES):
        assert phase in won["timings"], f"no timing for {phase}: {won['timings']}"
    for t in tried:  # every failure names its step
        assert t["success"] or t["reason"].split(":")[0], t


def test_an_execution_past_its_timeout_is_cancelled_and_waited_for():
    """The executor's own execute_timeout_s path, through the same graph and requests with an
    execute_timeout_s of 10 s: the plan (9 s of motion and hold) fits, so the goal is accepted,
    but its real run (the arms' settle and arrival waits, ~12 s) does not: the executor
    cancels the action, waits until the arms have stopped, and its reason says both. Requests
    go until one reaches the execution."""
    lines: list[str] = []
    run = requests_through_graph(
        [GraphRequest(LIFT_OBJECT, DEMO_METHOD, seed=s) for s in SEEDS], domain_id=DOMAIN,
        ready_timeout=180.0, request_timeout=240.0, log=lines.append,
        parameters={"executor": {"execute_timeout_s": 10.0}},
        until=lambda answer: answer.get("reason", "").startswith("execute"))  # fmt: skip
    reasons = [a.get("reason", "") for a in run.answers]
    print("\nexecute-timeout requests: " + json.dumps(reasons, indent=1))
    assert run.node_exits == [], "a node died during the requests:\n" + "\n".join(lines[-80:])
    executed = [r for r in reasons if r.startswith("execute")]
    assert executed, f"no request reached the execution: {reasons}"
    reason = executed[0]
    assert "did not finish within 10.0 s" in reason, reason
    assert "cancelled; it stopped" in reason and "cancelled)" in reason, reason
