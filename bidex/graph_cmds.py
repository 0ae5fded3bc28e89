"""The commands around the grasp graph, registered on the ``bidex`` parser: ``bidex trials``
(:mod:`bidex.trials`), ``bidex placements`` (:mod:`bidex.placements`); ``bidex bench graph``
is :func:`bidex.graph_bench.bench_graph` (called by :mod:`bidex.bench`).

The names other modules import from here stay importable (re-exported): the demo's request
and checkpoint, the graph runner, the trial protocol.
"""

from __future__ import annotations

import argparse

from bidex.graph_bench import (
    CHECKPOINT,
    DEMO_OBJECT,
    DEMO_SEED,
    GraphRequest,
    GraphRun,
    bench_graph,
    choose_method,
    free_domain_id,
    parse_seeds,
    requests_through_graph,
)
from bidex.placements import RESTING_FACES, placement_pose, run_placements
from bidex.rss import RssSampler
from bidex.trials import (
    QUICK_OBJECTS,
    TRIAL_OBJECTS,
    TrialConfig,
    TrialRunner,
    merge_trial_results,
    run_trials,
    trial_pose,
    trial_rows,
)

__all__ = ["CHECKPOINT", "DEMO_OBJECT", "DEMO_SEED", "QUICK_OBJECTS", "RESTING_FACES",
           "TRIAL_OBJECTS", "GraphRequest", "GraphRun", "RssSampler", "TrialConfig",
           "TrialRunner", "add_parsers", "bench_graph", "choose_method", "free_domain_id",
           "merge_trial_results", "parse_seeds", "placement_pose", "requests_through_graph",
           "run_placements", "run_trials", "trial_pose", "trial_rows"]  # fmt: skip


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register the graph subcommands on the ``bidex`` parser."""
    from bidex import placements, trials

    placements.add_parser(sub)
    trials.add_parser(sub)
