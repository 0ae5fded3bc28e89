"""Refined grasps the arms can and cannot execute, without and with the arms in generation.

One trial pose per object (the trial protocol's first pose of that object), the in-process
pipeline up to the IK filter (perception, affordance, refine, reachability) for ``ours`` and
``ours-reach`` from the same cloud seed; every refined candidate's two palms are drawn from
above on the table, green where the IK filter accepts the grasp and red where it rejects it,
with the arm bases. Counts and the filter's reasons go to the JSON.

    .venv/bin/python scripts/reach_grasps_png.py --objects bucket/000 basin/001 \
        --png docs/reach_grasps.png --json results/reach_grasps.json
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from bidex.provenance import provenance, write_json
from bidex.trials import TRIAL_OBJECTS, TrialConfig, TrialRunner, trial_models, trial_pose

METHODS = ("ours", "ours-reach")


def candidates_and_reachability(runner: TrialRunner, asset, pose, method: str, seed: int
                                ) -> tuple[np.ndarray, np.ndarray, Counter]:  # fmt: skip
    """Palm positions [N, 2, 3] of every refined candidate, whether the IK filter accepts
    each [N], and its reasons for the others."""
    from bidex_arm_ik.execution import palm_poses_of

    res = runner.pipeline_result(asset, pose=pose, method=method, seed=seed, execute=False)
    grasps = res.candidates
    if grasps is None:
        raise SystemExit(f"{method}: no candidates ({res.stage}: {res.reason})")
    ok, reasons = np.zeros(len(grasps), bool), Counter()
    for i in range(len(grasps)):  # the filter's own check, per candidate, to colour each
        palms = palm_poses_of(grasps, i)
        r = runner.checker.check_bimanual(palms["right"], palms["left"])
        ok[i] = r.reachable
        if not r.reachable:
            reasons[r.reason.split(" (")[0]] += 1
    return np.asarray(grasps.wrist_pos), ok, reasons


def draw(rows: list[dict], png: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bidex_common.arm import DEFAULT_LAYOUT, SIDES

    objects = sorted({r["object"] for r in rows}, key=[r["object"] for r in rows].index)
    fig, axes = plt.subplots(len(objects), len(METHODS), figsize=(4.2 * len(METHODS),
                             3.8 * len(objects)), squeeze=False, constrained_layout=True)
    center, half = DEFAULT_LAYOUT.table_box()
    for r in rows:
        ax = axes[objects.index(r["object"]), METHODS.index(r["method"])]
        pos, ok = np.asarray(r["palms"]), np.asarray(r["reachable"], bool)
        ax.add_patch(plt.Rectangle((center[0] - half[0], center[1] - half[1]), 2 * half[0],
                                   2 * half[1], fill=False, ls="--", color="0.5"))
        for s in SIDES:
            b = DEFAULT_LAYOUT.base_pose(s)[0]
            ax.plot(b[0], b[1], "o", color="k", ms=7)
        for h, marker in enumerate(("o", "s")):  # right palm circles, left squares
            ax.scatter(pos[~ok, h, 0], pos[~ok, h, 1], c="tab:red", marker=marker, s=22,
                       label="rejected" if h == 0 else None)
            ax.scatter(pos[ok, h, 0], pos[ok, h, 1], c="tab:green", marker=marker, s=22,
                       label="reachable" if h == 0 else None)
        for k in range(len(pos)):
            ax.plot(pos[k, :, 0], pos[k, :, 1], color="tab:green" if ok[k] else "tab:red",
                    lw=0.5, alpha=0.4)
        ax.set_title(f"{r['object']}, {r['method']}: {int(ok.sum())}/{len(ok)} reachable",
                     fontsize=10)
        ax.set_xlim(-0.05, 1.0)
        ax.set_ylim(-0.65, 0.65)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    axes[0, 0].legend(loc="lower right", fontsize=8)
    fig.suptitle("Refined grasps from above: palms (right o, left s) the IK filter accepts or "
                 "rejects; table dashed, arm bases black", fontsize=10)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", nargs="+", default=["bucket/000", "basin/001"],
                   help="trial objects (their first trial pose)")
    p.add_argument("--png", default="docs/reach_grasps.png")
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args()
    cfg = TrialConfig(methods=METHODS, workers=1, torch_threads=1)
    runner = TrialRunner(cfg)
    from bidex_common.objects import load_object

    rows = []
    for oid in args.objects:
        k = TRIAL_OBJECTS.index(oid) if oid in TRIAL_OBJECTS else 0
        asset = load_object(oid)
        pose, xy, yaw = trial_pose(asset, cfg, k, 0)
        seed = cfg.seed * 100_000 + k * 1000
        for method in METHODS:
            palms, ok, reasons = candidates_and_reachability(runner, asset, pose, method, seed)
            print(f"{oid} {method}: {int(ok.sum())}/{len(ok)} reachable; rejected: "
                  f"{dict(reasons.most_common())}", flush=True)
            rows.append({"object": oid, "method": method, "seed": seed,
                         "xy": [round(v, 6) for v in xy], "yaw": round(yaw, 6),
                         "n_candidates": len(ok), "n_reachable": int(ok.sum()),
                         "rejected_by_reason": dict(reasons.most_common()),
                         "palms": np.round(palms, 4).tolist(),
                         "reachable": ok.tolist()})  # fmt: skip
    print(f"wrote {draw(rows, Path(args.png))}")
    write_json(args.json, {"objects": args.objects, "methods": list(METHODS),
                           "steps": cfg.steps, "n_candidates": cfg.n_candidates,
                           "png": args.png, "rows": rows,
                           "provenance": provenance(trial_models(cfg))})  # fmt: skip


if __name__ == "__main__":
    main()
