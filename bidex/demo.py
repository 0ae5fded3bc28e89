"""``bidex demo``: the most complete pipeline that exists today, on built-in defaults.

Synthesizes bimanual grasps for one library object with the BimanGrasp energy and annealer,
validates every candidate in MuJoCo under the six-direction protocol, and saves a picture of
the best grasps plus a JSON report. (The ROS 2 graph demo replaces this once the node graph
lands; see the README for what works today.)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--object", default="box/000")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="out/demo", help="output folder")
    parser.add_argument("--json", metavar="PATH")
    parser.add_argument("--quick", action="store_true")


def run(args: argparse.Namespace) -> int:
    import torch

    from bidex.cli import _load_asset, command_line, write_json
    from bidex_affordance.synthesis import synthesize
    from bidex_refine.methods import get_method
    from bidex_sim_bridge.render import render_grasps

    torch.set_num_threads(2)
    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    asset = _load_asset(args.object, None)
    # The BimanGrasp annealer needs thousands of steps from a random start (bidex bench synth:
    # ~0% valid at 1K steps, ~20% at 10K); by 6K steps its temperature has all but vanished.
    steps, batch = (200, 16) if args.quick else (6000, 24)
    method = get_method("bimangrasp")
    print(f"[demo] {asset.id} ({asset.category}, {asset.extent_m:.2f} m, {asset.mass:.2f} kg): "
          f"{batch} candidate pairs x {steps} optimiser steps, then MuJoCo validation")  # fmt: skip
    res = synthesize(asset, method, steps, batch, seed=args.seed)
    summary = res.summary()
    grasps_path = res.save(out / "grasps.npz", {"method": method.name, "demo": True})
    order = np.argsort(~res.validation.success, kind="stable")[:3]
    titles = [f"#{i}: {'VALID' if res.validation.success[i] else res.validation.reason[i]}"
              for i in order]  # fmt: skip
    png = render_grasps(asset, res.grasps[order], out / "demo.png", titles, max_grasps=3)
    report = {
        "command": command_line(),
        "success": bool(summary["n_success"] > 0),
        "reason": "" if summary["n_success"] else "no candidate passed the validator",
        **summary,
        "grasps_file": str(grasps_path),
        "picture": str(png),
        "total_s": round(time.perf_counter() - t0, 1),
    }
    print(f"[demo] {summary['n_success']}/{summary['n_candidates']} grasps valid "
          f"({100 * summary['success_rate']:.1f}%), failures {summary['failure_reasons']}")
    print(f"[demo] optimise {summary['optimize_s']} s, validate {summary['validate_s']} s; "
          f"picture {png}")  # fmt: skip
    write_json(args.json or str(out / "demo.json"), report)
    return 0
