"""Commands that drive the ROS 2 grasp graph: ``bidex trials`` and ``bidex bench graph``."""

from __future__ import annotations

import argparse


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register the graph subcommands on the ``bidex`` parser."""


def bench_graph(args: argparse.Namespace) -> dict:
    """Latency per phase of a grasp request through the graph."""
    raise SystemExit("bidex bench graph: not built yet (issue 6)")
