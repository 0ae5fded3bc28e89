"""``bidex trials --through-graph``: the trial protocol's requests sent through a launched graph
(real processes, loopback DDS) as well as in-process through the same pipeline
(:func:`bidex.pipeline.run_pipeline`), side by side in the JSON.

A tiny budget (2 optimiser steps, 2 candidates, bimangrasp) decides both runs well past the
noise: no grasp of it survives the reachability filter, the planner and the execution, so the
two must agree on the outcome of every trial, and both must have run every stage up to the
one that failed (spawned at the trial's pose, perceived, refined with the trial's seed).
Skipped only when ros_ws/install does not exist.
"""

from __future__ import annotations

import json

from ros_harness import needs_ros_build

from bidex.cli import main

pytestmark = needs_ros_build

PAST_REFINE = ("ik", "plan", "execute")


def test_trials_through_the_graph_agree_with_the_in_process_pipeline(tmp_path):
    out = tmp_path / "trials.json"
    assert main(["trials", "--objects", "box/000", "--trials", "2", "--methods", "bimangrasp",
                 "--steps", "2", "--candidates", "2", "--through-graph", "2",
                 "--json", str(out)]) == 0  # fmt: skip
    d = json.loads(out.read_text())
    tg = d["through_graph"]
    print("\nthrough the graph: " + json.dumps(tg, indent=1))
    assert tg["node_exits"] == [], tg["node_exits"]
    assert len(tg["trials"]) == 2
    for pair, rec in zip(tg["trials"], d["trials"], strict=True):
        assert (pair["object"], pair["trial"], pair["method"], pair["seed"]) == (
            rec["object"], rec["trial"], rec["method"], rec["seed"])
        for side in ("in_process", "graph"):
            stage = pair[side]["stage"]
            assert stage.split(":")[0] in PAST_REFINE, (side, pair[side])
        assert {"perception", "refine"} <= set(pair["graph"]["timings"]), pair
    assert tg["agreement"]["same_success"] == tg["agreement"]["of"] == 2, tg["agreement"]
