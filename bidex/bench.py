"""``bidex bench``: measurements printed and saved as JSON (never timed assertions in tests).

Speeds are compared as ratios measured within one run; this machine is shared and noisy.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from bidex.paths import repo_path
from bidex.provenance import write_result


def _machine(load_before: tuple[float, float, float]) -> dict:
    """What the figures were measured on; the load averages say whether the machine was
    shared at the time (a busy machine slows every timing)."""
    import mujoco

    return {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(),
            "torch": torch.__version__, "mujoco": mujoco.__version__,
            "load_avg_1m_before": round(load_before[0], 2),
            "load_avg_1m_after": round(os.getloadavg()[0], 2)}  # fmt: skip


def _synth_batch(object_id: str, steps: int, batch: int, seed: int):
    from bidex_common.objects import load_object
    from bidex_refine.energy import GraspEnergy
    from bidex_refine.hand_pair import HandPair
    from bidex_refine.initializations import initial_state, random_init
    from bidex_refine.methods import get_method
    from bidex_refine.object_model import ObjectModel
    from bidex_refine.optimizer import optimize

    asset = load_object(object_id)
    method = get_method("bimangrasp")
    hands = HandPair()
    pose, idx = initial_state(hands, *random_init(asset, batch, seed), seed)
    energy = GraspEnergy(ObjectModel.from_asset(asset), method.energy, hands)
    res = optimize(energy, pose, idx, steps, method.annealing, seed=seed)
    return asset, hands.to_grasp(res.pose, object_id=asset.id)


def bench_validate(args: argparse.Namespace) -> dict:
    """Validator throughput on optimiser output (a realistic mix of failures and successes),
    with 1 and 2 rollout threads in the same run."""
    from bidex_sim_bridge.validator import GraspValidator, ValidationConfig

    objects = ["box/000", "pot/003"] if args.quick else ["box/000", "pot/003", "bucket/002",
                                                          "crate/010"]  # fmt: skip
    steps, batch = (200, 16) if args.quick else (1000, 64)
    rows = []
    for oid in objects:
        asset, grasps = _synth_batch(oid, steps, batch, seed=0)
        for threads in (1, 2):
            v = GraspValidator(asset, ValidationConfig(threads=threads))
            res = v.validate(grasps)
            s = res.summary()
            rows.append({"object": oid, "threads": threads, "n": len(grasps),
                         "n_success": s["n_success"], "wall_s": s["wall_s"],
                         "grasps_per_s": s["grasps_per_s"],
                         "failure_reasons": s["failure_reasons"]})  # fmt: skip
            print(f"{oid:<12} threads={threads} {len(grasps)} grasps in {s['wall_s']:.2f}s = "
                  f"{s['grasps_per_s']} grasps/s  ({s['n_success']} valid, "
                  f"{s['failure_reasons']})")  # fmt: skip
    # Worst case: every grasp survives all six directions (full 6 x 1.7 s of physics each).
    from bidex_sim_bridge.fixtures import box_asset, palm_clamp

    clamp_n = 8 if args.quick else 32
    for threads in (1, 2):
        v = GraspValidator(box_asset(), ValidationConfig(threads=threads))
        res = v.validate(palm_clamp(n=clamp_n))
        s = res.summary()
        rows.append({"object": "clamp-box (all valid)", "threads": threads, "n": clamp_n,
                     "n_success": s["n_success"], "wall_s": s["wall_s"],
                     "grasps_per_s": s["grasps_per_s"]})  # fmt: skip
        print(f"all-valid clamp threads={threads}: {s['grasps_per_s']} grasps/s")
    total = {t: sum(r["n"] for r in rows if r["threads"] == t and "clamp" not in r["object"])
             for t in (1, 2)}  # fmt: skip
    wall = {t: sum(r["wall_s"] for r in rows if r["threads"] == t and "clamp" not in r["object"])
            for t in (1, 2)}  # fmt: skip
    summary = {
        "mixed_grasps_per_s_2threads": round(total[2] / wall[2], 2),
        "mixed_grasps_per_s_1thread": round(total[1] / wall[1], 2),
        "thread_speedup": round(wall[1] / wall[2], 2),
    }
    print(summary)
    return {"rows": rows, **summary}


def bench_synth(args: argparse.Namespace) -> dict:
    """Optimiser step time vs batch size, and validated success vs steps (Fig.-3 style) for
    bimangrasp and uni2bim on a fixed subset (first seen and first unseen instance of every
    seen category), with validated grasps per CPU-second."""
    from bidex_common.objects import list_objects, load_object
    from bidex_refine.energy import GraspEnergy
    from bidex_refine.hand_pair import HandPair
    from bidex_refine.initializations import initial_state, random_init
    from bidex_refine.methods import get_method
    from bidex_refine.object_model import ObjectModel
    from bidex_refine.optimizer import optimize
    from bidex_sim_bridge.validator import GraspValidator

    hands = HandPair()
    out: dict = {"step_time": [], "success_vs_steps": []}
    asset = load_object("pot/003")
    obj = ObjectModel.from_asset(asset)
    sizes = (64, 256) if args.quick else (64, 256, 1024)
    if args.skip_step_time:
        sizes = ()
    for b in sizes:
        pose, idx = initial_state(hands, *random_init(asset, b, 0), 0)
        energy = GraspEnergy(obj, get_method("bimangrasp").energy, hands)
        optimize(energy, pose, idx, 2)  # warm-up
        n = 5 if args.quick else 20
        # the median of rounds: one round on this shared machine varies by a third
        rounds = [optimize(energy, pose, idx, n).wall_s / n * 1e3
                  for _ in range(2 if args.quick else 7)]  # fmt: skip
        ms = statistics.median(rounds)
        out["step_time"].append({"batch": b, "ms_per_step": round(ms, 1),
                                 "rounds_ms": [round(r, 1) for r in rounds]})  # fmt: skip
        print(f"optimizer step B={b}: {ms:.1f} ms (median of {len(rounds)} rounds of {n} "
              f"steps; {min(rounds):.1f}-{max(rounds):.1f})")  # fmt: skip

    if args.only_step_time:
        return out
    infos = list_objects()
    cats = sorted({i.category for i in infos if i.split == "seen"})
    subset = []
    for c in cats:
        for split in ("seen", "unseen"):
            subset.append(next(i.id for i in infos if i.category == c and i.split == split))
    if args.quick:
        subset = subset[:2]
    checkpoints = (10, 100) if args.quick else (10, 100, 1000, 10000)
    batch = 8 if args.quick else args.batch
    from tqdm import tqdm

    # Resume: an interrupted run's JSON already holds finished objects (rows are per object).
    previous: list[dict] = []
    if args.json and Path(args.json).exists():
        import json

        previous = json.loads(Path(args.json).read_text()).get("success_vs_steps", [])
    out["success_vs_steps"] = [r for r in previous if r["steps"] in checkpoints]
    for method_name in args.methods.split(","):
        method = get_method(method_name)
        counts = {k: [0, 0] for k in checkpoints}
        cpu = {k: 0.0 for k in checkpoints}
        for oid in tqdm(subset, desc=method_name, unit="object"):
            done = [r for r in out["success_vs_steps"]
                    if r["method"] == method_name and r["object"] == oid]  # fmt: skip
            if len(done) == len(checkpoints):
                for r in done:
                    counts[r["steps"]][0] += r["n_success"]
                    counts[r["steps"]][1] += r["n"]
                    cpu[r["steps"]] += r.get("cpu_s", 0.0)
                continue
            asset = load_object(oid)
            obj = ObjectModel.from_asset(asset)
            energy = GraspEnergy(obj, method.energy, hands)
            pose, idx = initial_state(hands, *random_init(asset, batch, 1), 1)
            c0 = time.process_time()
            res = optimize(energy, pose, idx, max(checkpoints), method.annealing, seed=1,
                           snapshot_steps=checkpoints)  # fmt: skip
            opt_cpu = time.process_time() - c0
            validator = GraspValidator(asset)
            for k in checkpoints:
                c1 = time.process_time()
                v = validator.validate(hands.to_grasp(res.snapshots[k][0], object_id=oid))
                counts[k][0] += v.n_success
                counts[k][1] += len(v)
                cpu_k = opt_cpu * k / max(checkpoints) + (time.process_time() - c1)
                cpu[k] += cpu_k
                out["success_vs_steps"].append({
                    "method": method_name, "object": oid, "steps": k, "n": len(v),
                    "n_success": v.n_success, "cpu_s": round(cpu_k, 2),
                    "reasons": v.summary()["failure_reasons"],
                })  # fmt: skip
            if args.json:  # partial results survive an interrupted run
                write_result(args.json, {"complete": False, **out})
        for k in checkpoints:
            s, n = counts[k]
            rate = s / n if n else 0.0
            out.setdefault("summary", []).append({
                "method": method_name, "steps": k, "n_objects": len(subset), "n_candidates": n,
                "success_rate": round(rate, 4),
                "valid_per_cpu_s": round(s / cpu[k], 4) if cpu[k] else 0.0,
            })  # fmt: skip
            print(f"{method_name:<11} steps={k:<6} success {s}/{n} = {100 * rate:.1f}%")
    if args.png:
        plot_success_vs_steps(out["summary"], Path(args.png))
        out["plot"] = args.png
    return out


def merge_synth(paths: list[str], json_out: str, png: str) -> None:
    """Combine several ``bench synth`` JSON files (e.g. one per method, run in parallel)."""
    import json

    merged: dict = {"sources": [], "step_time": [], "success_vs_steps": [], "summary": []}
    for p in paths:
        data = json.loads(Path(p).read_text())
        merged["sources"].append({"file": p, "command": data.get("command"),
                                  "wall_s": data.get("wall_s"),
                                  "provenance": data.get("provenance")})  # fmt: skip
        for key in ("step_time", "success_vs_steps", "summary"):
            merged[key] += data.get(key, [])
    plot_success_vs_steps(merged["summary"], Path(png))
    merged["plot"] = png
    write_result(json_out, merged)


def plot_success_vs_steps(summary: list[dict], path: Path,
                          title: str = "success vs steps (MuJoCo protocol)") -> None:  # fmt: skip
    """Validated success (%) against optimiser steps, one line per method (rows with
    ``method``, ``steps``, ``success_rate``); shared by bench synth and eval steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for method in sorted({r["method"] for r in summary}):
        rows = [r for r in summary if r["method"] == method]
        ax.plot([r["steps"] for r in rows], [100 * r["success_rate"] for r in rows], "o-",
                label=method)  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlabel("optimiser steps")
    ax.set_ylabel("validated success (%)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    if args.merge:
        merge_synth(args.merge, args.json or "results/bench_synth.json",
                    args.png or "results/bench_synth.png")  # fmt: skip
        return 0
    from bidex.affordance_cmds import bench_predict
    from bidex.graph_cmds import bench_graph

    fn = {"validate": bench_validate, "synth": bench_synth, "predict": bench_predict,
          "graph": bench_graph}[args.what]  # fmt: skip
    t0, load = time.perf_counter(), os.getloadavg()
    result = fn(args)
    payload = {"complete": True, "machine": _machine(load),
               "wall_s": round(time.perf_counter() - t0, 1), **result}  # fmt: skip
    default = Path("out" if args.quick else "results") / f"bench_{args.what}.json"
    write_result(args.json or str(default), payload, bench_checkpoints(args.what))
    return 0


def bench_checkpoints(what: str) -> list[Path]:
    """The model files a benchmark reads: predict loads the shipped affordance model, the
    graph the affordance node's ``checkpoint`` in config/graph.yaml (its launch config)."""
    from bidex_affordance.defaults import AFFORDANCE_CHECKPOINT

    if what == "predict":
        return [repo_path(AFFORDANCE_CHECKPOINT)]
    if what == "graph":
        import yaml

        config = yaml.safe_load(repo_path("config/graph.yaml").read_text())
        params = config.get("affordance", {}).get("ros__parameters", {})
        return [repo_path(params.get("checkpoint", AFFORDANCE_CHECKPOINT))]
    return []


__all__ = ["run", "np"]
