"""``bidex demo``: the main job -- the ROS 2 graph in simulation grasps an object.

Default: launch the whole graph (:data:`bidex.launcher.DEFAULT_NODES`, each node its own
process, Fast DDS on loopback, a private ROS domain), ask the executor for a grasp of a seen
library object (``/bidex/grasp``: spawn, perceive, affordance keypoints, refine, IK filter,
then pre-grasp -> approach -> close -> lift 15 cm -> hold 2 s), print the answer with the
latency of every step, save the camera's view after the hold (the lifted object, or what is
left of the attempt) as ``demo.png`` and the answer as ``demo.json`` (at least ``success`` and
``reason``). Method ``ours`` needs the trained affordance checkpoint
(``models/affordance.pt``); without it the demo says so and falls back to ``bimangrasp``.

``--offline`` runs the earlier demo instead, without ROS: in-process synthesis of bimanual
grasps for the object with the BimanGrasp energy and annealer, every candidate validated in
MuJoCo under the six-direction protocol, a picture of the best grasps and a JSON report.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from bidex.graph_bench import CHECKPOINT, DEMO_METHOD, DEMO_OBJECT, DEMO_SEED


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--object", default=DEMO_OBJECT, help="library id (bidex objects)")
    parser.add_argument("--method", default=DEMO_METHOD,
                        help=f"default {DEMO_METHOD} (needs the trained checkpoint; else "
                             "bimangrasp); ours, bimangrasp, uni2bim, ours-uni")  # fmt: skip
    parser.add_argument("--steps", type=int,
                        help="optimiser steps (default: the refine node's, 600; --quick 50)")
    parser.add_argument("--candidates", type=int,
                        help="hand pairs (default: the refine node's, 16; --quick 4)")
    parser.add_argument("--seed", type=int, default=DEMO_SEED,
                        help=f"request seed (keypoint sampling, refinement; default {DEMO_SEED})")
    parser.add_argument("--out", default="out/demo", help="output folder")
    parser.add_argument("--json", metavar="PATH", help="report (default OUT/demo.json)")
    parser.add_argument("--quick", action="store_true", help="tiny budgets (smoke test)")
    parser.add_argument("--offline", action="store_true",
                        help="no ROS graph: in-process synthesis + MuJoCo validation")
    parser.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID of the demo's graph")
    parser.add_argument("--checkpoint", default=CHECKPOINT,
                        help="affordance checkpoint the graph loads (method ours)")
    parser.add_argument("--timeout", type=float, default=600.0,
                        help="seconds the grasp request may take")


def run(args: argparse.Namespace) -> int:
    return run_offline(args) if args.offline else run_graph(args)


def run_graph(args: argparse.Namespace) -> int:
    from bidex.graph_bench import GraphRequest, choose_method, requests_through_graph
    from bidex.paths import repo_path
    from bidex.provenance import command_line, write_json
    from bidex_common.objects import UnknownObjectError, load_object

    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        asset = load_object(args.object)
    except UnknownObjectError as exc:
        raise SystemExit(f"bidex demo: {exc}") from None
    method, note = choose_method(args.method, args.checkpoint,
                                 log=lambda s: print(s.replace("[graph]", "[demo]")))
    steps = args.steps if args.steps is not None else (50 if args.quick else 0)
    n = args.candidates if args.candidates is not None else (4 if args.quick else 0)
    budget = f"{n or 'default'} candidates x {steps or 'default'} steps"
    print(f"[demo] {asset.id} ({asset.category}, {asset.extent_m:.2f} m, {asset.mass:.2f} kg): "
          f"launching the ROS 2 graph, then one grasp request ({method}, {budget})")
    png = out / "demo.png"
    title = f"bidex demo: {asset.id}, {method}"
    params = {"affordance": {"checkpoint": str(repo_path(args.checkpoint))}}
    request = GraphRequest(asset.id, method, steps, n, args.seed, execute=True, png=str(png),
                           title=title)  # fmt: skip
    run = requests_through_graph([request], domain_id=args.domain_id,
                                 request_timeout=args.timeout, parameters=params,
                                 log=lambda s: print(f"[demo] {s}"),
                                 log_file=out / "graph.log")  # fmt: skip
    a = run.answers[0]
    timings = a.get("timings", {})
    ok = bool(a.get("success"))
    lift = a.get("lift_height_m")
    print(f"[demo] {'SUCCESS' if ok else 'FAILURE'}: "
          + (f"lifted {100 * lift:.1f} cm and held" if ok else a.get("reason", "")))
    if timings:
        print("[demo] per step: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    picture = a.get("png")
    if picture:
        print(f"[demo] picture after the attempt: {picture}")
    elif a.get("png_error"):
        print(f"[demo] no picture: {a['png_error']}")
    report = {
        "command": command_line(),
        "success": ok,
        "reason": a.get("reason", ""),
        "object": asset.id,
        "method": method,
        "method_requested": args.method,
        "method_note": note,
        "steps": steps or "refine node default",
        "n_candidates": n or "refine node default",
        "lift_height_m": lift,
        "timings_s": timings,
        "grasp": a.get("grasp"),
        "energy": a.get("energy"),
        "picture": picture,
        "graph_ready_s": round(run.ready_s, 1),
        "request_wall_s": round(run.client_s[0], 1),
        "graph_peak_rss_mb": run.rss.get("peak_total_mb"),
        "pipeline": "ROS 2 graph: " + ", ".join(run.nodes) + " (one process each)",
        "graph_log": str(out / "graph.log"),
        "node_exits": run.node_exits,
        "total_s": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    if not picture and not ok and "graph did not start" in report["reason"]:
        report["graph_log_tail"] = run.log_tail
    path = args.json or str(out / "demo.json")
    write_json(path, report)
    got_answer = "timings" in a  # the executor answered (a failed grasp is still a result)
    return 0 if got_answer else 1


def run_offline(args: argparse.Namespace) -> int:
    """The ROS-free demo: synthesize + validate grasps in-process."""
    import torch

    from bidex.assets import load_asset as _load_asset
    from bidex.provenance import command_line, write_json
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
    steps = args.steps if args.steps is not None else steps
    batch = args.candidates if args.candidates is not None else batch
    method = get_method("bimangrasp")
    print(f"[demo] {asset.id} ({asset.category}, {asset.extent_m:.2f} m, {asset.mass:.2f} kg): "
          f"{batch} candidate pairs x {steps} optimiser steps, then MuJoCo validation "
          "(offline: no ROS graph)")  # fmt: skip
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
        "pipeline": "offline: in-process synthesis + MuJoCo validation (no ROS graph)",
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
