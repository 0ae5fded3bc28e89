"""``bidex diagnose``: why refined starts fail, per candidate, at the start and over steps.

For each method and object, :func:`bidex_affordance.diagnosis.diagnose_object` records every
candidate's palm and contact distances, energy terms, energy-filter and validator verdicts
and the term that blocks validity; this command writes those rows and their summary per
(method, steps) with provenance, a figure of outcome shares against steps and of the
start's palm distances, and renders of typical failed starts beside a validated grasp.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bidex.paths import repo_path
from bidex_affordance.defaults import DDPM_CHECKPOINT, GRASP_PRIOR, JOINT_CHECKPOINT

DEFAULT_METHODS = "ours,ours-ray,oracle,oracle-ray,bimangrasp"
#: blocking terms in plot order, with the outcome "valid" first
OUTCOMES = ("valid", "slip", "penetration", "hand_collision", "self_collision", "invalid",
            "filter:dis", "filter:pen", "filter:dis+pen")
COLOURS = {"valid": "#2ca02c", "slip": "#ff7f0e", "penetration": "#d62728",
           "hand_collision": "#9467bd", "self_collision": "#8c564b", "invalid": "#7f7f7f",
           "filter:dis": "#1f77b4", "filter:pen": "#e377c2", "filter:dis+pen": "#17becf"}


def _steps(text: str) -> tuple[int, ...]:
    try:
        steps = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--steps must be comma-separated integers: {text!r}") from None
    if not steps or min(steps) <= 0:
        raise argparse.ArgumentTypeError(f"--steps must be positive step counts: {text!r}")
    return steps


def cmd_diagnose(args: argparse.Namespace) -> int:
    import warnings

    from tqdm import tqdm

    from bidex.eval_cmds import _sources
    from bidex.provenance import write_result
    from bidex_affordance.diagnosis import DiagnosisConfig, diagnose_object, summarize
    from bidex_common.objects import load_object
    from bidex_refine.methods import METHODS

    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise SystemExit(f"error: unknown methods {unknown} (one of {sorted(METHODS)})")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assets = {oid: load_object(oid) for oid in args.objects}
    sources, tags, files = _sources(args, methods, list(assets))
    skipped = {m: why for m in methods if (why := sources.missing(m))}
    for m, why in skipped.items():
        print(f"[diagnose] skipping {m}: {why}")
    # oracle starts need each object's label keypoints: an object without them is skipped
    for m in methods:
        if m not in skipped and METHODS[m].keypoint_source == "labels":
            missing = [o for o in assets if o not in sources.labels]
            if missing:
                print(f"[diagnose] {m}: no labels for {missing} (skipped there)")
    run_methods = [m for m in methods if m not in skipped]
    config = DiagnosisConfig(candidates=args.candidates, steps=args.steps, seed=args.seed,
                             threads=args.threads)  # fmt: skip
    jobs = [(m, o) for m in run_methods for o in assets
            if not (METHODS[m].keypoint_source == "labels" and o not in sources.labels)]
    rows, runs = [], []
    for m, oid in tqdm(jobs, desc="diagnose", unit="run"):
        diagnosis = diagnose_object(m, assets[oid], sources, config)
        rows += diagnosis.rows
        runs.append(diagnosis)
    summary = summarize(rows)
    _print_summary(summary)
    plots = {}
    if args.png:
        plots["plot"] = str(_plot(summary, rows, run_methods, config.budgets(), args.png))
        print(f"wrote {args.png}")
    starts_png = args.starts_png or (
        str(Path(args.png).with_name(Path(args.png).stem + "_starts.png")) if args.png else None)
    if starts_png:
        picked = _render_starts(runs, assets, config.budgets()[-1], starts_png,
                                args.starts_method)  # fmt: skip
        if picked:
            plots["starts_plot"] = starts_png
            plots["starts_rendered"] = picked
            print(f"wrote {starts_png}")
    manifest = Path(args.data) / "manifest.json"
    payload = {"methods": run_methods, "objects": list(assets), "candidates": args.candidates,
               "steps": list(config.budgets()), "seed": args.seed, "sources": tags,
               "skipped": skipped, **plots, "summary": summary, "rows": rows}  # fmt: skip
    write_result(args.json, payload, checkpoints=files.values(),
                 data_manifest=manifest if "labels" in tags and manifest.is_file() else None)
    return 0


def _print_summary(summary: list[dict]) -> None:
    print(f"{'method':<12} {'steps':>5} {'valid':>7} {'filter ok':>9} "
          f"{'palm sdf q25/50/75 (mm)':>24} {'contact |sdf| med (mm)':>22}  blocking")
    for s in summary:
        palm = "/".join(f"{1000 * v:.0f}" for v in s["palm_sdf_m"])
        blocking = ", ".join(f"{k} {v}" for k, v in s["blocking"].items())
        print(f"{s['method']:<12} {s['steps']:>5} {s['n_valid']:>3}/{s['n']:<3} "
              f"{s['n_filter_passed']:>9} {palm:>24} "
              f"{1000 * s['contact_abs_mean_m'][1]:>22.1f}  {blocking}")


def _plot(summary: list[dict], rows: list[dict], methods: list[str], budgets: tuple[int, ...],
          path: str) -> Path:  # fmt: skip
    """Per method, stacked outcome shares against steps (top); below, the start's palm
    distances per method, the median contact distance against steps and, for keypoint
    methods, the start's approach-vs-normal angles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    by_key = {(s["method"], s["steps"]): s for s in summary}
    n = max(len(methods), 3)
    fig, axes = plt.subplots(2, n, figsize=(3.4 * n, 7.2), squeeze=False)
    labels = [str(b) for b in budgets]
    for col, m in enumerate(methods):
        ax = axes[0, col]
        bottom = np.zeros(len(budgets))
        for outcome in OUTCOMES:
            share = np.array([(by_key[(m, b)]["n_valid"] if outcome == "valid" else
                               by_key[(m, b)]["blocking"].get(outcome, 0)) / by_key[(m, b)]["n"]
                              for b in budgets])  # fmt: skip
            if share.any():
                ax.bar(labels, share, bottom=bottom, color=COLOURS[outcome], label=outcome)
            bottom += share
        ax.set_title(m, fontsize=10)
        ax.set_xlabel("optimiser steps")
        ax.set_ylim(0, 1)
        if col == 0:
            ax.set_ylabel("share of candidates")
    for col in range(len(methods), n):
        axes[0, col].set_axis_off()
    handles = {h.get_label(): h for ax in axes[0] for h in ax.get_legend_handles_labels()[0]}
    fig.legend(handles.values(), handles.keys(), loc="upper center", ncol=len(handles),
               fontsize=8, frameon=False)  # fmt: skip
    ax = axes[1, 0]
    starts = [[1000 * d for r in rows if r["method"] == m and r["steps"] == 0
               for d in r["palm_sdf_m"]] for m in methods]  # fmt: skip
    ax.boxplot(starts, showfliers=True)
    ax.set_xticks(range(1, len(methods) + 1), methods, rotation=30, fontsize=8)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_ylabel("start palm-centre SDF (mm, <0 inside)")
    ax.set_title("start: palm distance", fontsize=10)
    ax = axes[1, 1]
    for m in methods:
        ax.plot(range(len(budgets)), [1000 * by_key[(m, b)]["contact_abs_mean_m"][1]
                                      for b in budgets], marker="o", label=m)  # fmt: skip
    ax.set_xticks(range(len(budgets)), labels)
    ax.set_yscale("log")
    ax.set_xlabel("optimiser steps")
    ax.set_ylabel("median mean |contact SDF| (mm)")
    ax.set_title("contacts off the surface", fontsize=10)
    ax.legend(fontsize=7)
    ax = axes[1, 2]
    keypoint = [m for m in methods if "approach_vs_normal_deg" in next(
        r["start"] for r in rows if r["method"] == m)]
    if keypoint:
        ax.boxplot([[a for r in rows if r["method"] == m and r["steps"] == 0
                     for a in r["start"]["approach_vs_normal_deg"]] for m in keypoint])
        ax.set_xticks(range(1, len(keypoint) + 1), keypoint, rotation=30, fontsize=8)
        ax.set_ylabel("start approach vs inward normal (deg)")
        ax.set_title("start: facing the surface?", fontsize=10)
    else:
        ax.set_axis_off()
    for col in range(3, n):
        axes[1, col].set_axis_off()
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def _render_starts(runs, assets: dict, final: int, path: str,
                   prefer: str | None = None) -> list[dict]:  # fmt: skip
    """Renders of up to three typical failed starts (step 0 of candidates that failed at
    ``final`` with the run's commonest blocking term) of one keypoint method, next to a
    validated grasp of the same method and object. The run: of method ``prefer`` (else any
    keypoint method) the one with the most failures among those holding a valid grasp."""
    from collections import Counter

    import numpy as np
    import torch

    from bidex_refine.hand_pair import HandPair
    from bidex_sim_bridge.render import render_grasps

    candidates = []
    for run in runs:
        finals = {r["candidate"]: r for r in run.rows if r["steps"] == final}
        valid = [b for b, r in finals.items() if r["valid"]]
        failed = [b for b, r in finals.items() if not r["valid"]]
        keypoint = "approach_vs_normal_deg" in next(iter(finals.values()))["start"]
        if valid and failed and keypoint:
            candidates.append((run.method != prefer, -len(failed), len(candidates), run, finals))
    if not candidates:
        return []
    *_, run, finals = min(candidates)
    valid = [b for b, r in finals.items() if r["valid"]]
    commonest = Counter(r["blocking"] for r in finals.values() if r["blocking"]).most_common()
    order = {term: i for i, (term, _) in enumerate(commonest)}
    shown = sorted((b for b, r in finals.items() if not r["valid"]),
                   key=lambda b: (order[finals[b]["blocking"]], b))[:3]  # fmt: skip
    # the failed candidates' start poses, then the validated grasp's final pose
    poses = np.concatenate([run.poses[0][shown], run.poses[final][[valid[0]]]])
    grasps = HandPair().to_grasp(torch.as_tensor(poses), run.first_hand[[*shown, valid[0]]],
                                 run.object_id)  # fmt: skip
    titles = []
    for b in shown:
        start = finals[b]["start"]
        palm = "/".join(f"{1000 * d:.0f}" for d in start["palm_sdf_m"])
        angle = "/".join(f"{a:.0f}" for a in start["approach_vs_normal_deg"])
        titles.append(f"{run.method} start #{b}: palm {palm} mm out, {angle} deg off the "
                      f"normal; after {final} steps: {finals[b]['blocking']}")
    titles.append(f"{run.method} #{valid[0]} after {final} steps: VALID")
    render_grasps(assets[run.object_id], grasps, path, titles, max_grasps=len(titles))
    return [{"method": run.method, "object": run.object_id, "candidate": b,
             "shown": "start" if b in shown else f"valid after {final} steps"}
            for b in [*shown, valid[0]]]  # fmt: skip


def add_parser(sub) -> None:
    p = sub.add_parser("diagnose", help="why refined starts fail: per-candidate palm and contact "
                       "distances, energy terms and blocking terms over steps")
    p.add_argument("--methods", default=DEFAULT_METHODS, help="comma-separated methods")
    p.add_argument("--objects", nargs="+", default=["box/010", "pot/010", "bucket/010",
                   "kettle/010"], help="object ids")  # fmt: skip
    p.add_argument("--candidates", type=int, default=16, help="pairs per method and object")
    p.add_argument("--steps", type=_steps, default=(10, 100, 1000),
                   help="comma-separated snapshot budgets (the start, step 0, is added)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--threads", type=int, default=1, help="torch and validator threads")
    p.add_argument("--data", default="data/affordance", type=repo_path,
                   help="labelled dataset (oracle keypoints)")
    p.add_argument("--checkpoint", type=repo_path, default=None,
                   help="affordance checkpoint for ours / ours-ray (default: the shipped one)")
    p.add_argument("--joint-checkpoint", default=JOINT_CHECKPOINT, type=repo_path)
    p.add_argument("--ddpm-checkpoint", default=DDPM_CHECKPOINT, type=repo_path)
    p.add_argument("--prior", default=GRASP_PRIOR, type=repo_path,
                   help="grasp prior of the grasp-ready start (ours, oracle)")
    p.add_argument("--temperature", type=float, default=None,
                   help="keypoint sampling temperature of the model methods")
    p.add_argument("--json", metavar="PATH", help="results JSON (rows, summary, provenance)")
    p.add_argument("--png", metavar="PATH", help="figure: outcome shares and start distances")
    p.add_argument("--starts-png", metavar="PATH",
                   help="renders of failed starts beside a validated grasp (default: the "
                        "--png name with _starts)")  # fmt: skip
    p.add_argument("--starts-method", default="oracle-ray",
                   help="the keypoint method whose failed starts are rendered, if it ran")
    p.set_defaults(func=cmd_diagnose)
