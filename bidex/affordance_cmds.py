"""``bidex train``, ``bidex labels``, ``bidex predict``, ``bidex eval table2`` and
``bidex bench predict``."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bidex.paths import ROOT
from bidex_affordance.defaults import AFFORDANCE_CHECKPOINT, DDPM_CHECKPOINT
from bidex_affordance.defaults import JOINT_CHECKPOINT as _JOINT_CHECKPOINT

# The checkpoint that predict and the ROS graph load by default (trained by `bidex train`).
DEFAULT_CHECKPOINT = ROOT / AFFORDANCE_CHECKPOINT
PAPER_TABLE2 = {"first": (0.71, 0.59, 0.62), "second_gt": (0.63, 0.64, 0.69),
                "second_pred": (0.48, 0.52, 0.61)}  # fmt: skip
#: what each Table II row scores (written under the markdown table)
TABLE2_SETTINGS = {
    "first_split_half": "no model: the first-hand target of one random half of an object's "
                        "valid grasps against that of the other half (the labels' own "
                        "agreement; each half is a noisier density than the full target the "
                        "model is scored against, so a model can exceed it)",
    "second_neighbours": "no model: for each labelled pair, the multi-centre map of the "
                         "second keypoints of other grasps whose first keypoint lies within "
                         "one sigma of its own, against the pair's second-hand map (how far "
                         "a first contact fixes its partner in the labels; a reference for "
                         "`second_gt`; coverage: the share of pairs with such a neighbour)",
    "first": "the first-hand map against the object's multi-centre first-hand target (the "
             "density of all its valid grasps' keypoints, scaled to a maximum of 1)",
    "second_gt": "the second map conditioned on each labelled first keypoint, against that "
                 "pair's second-hand map",
    "second_pred": "the second map conditioned on the model's argmax first keypoint, against "
                   "the second-hand map of the labelled pair whose first keypoint is nearest "
                   "to it (first_gap: how far that is, in bounding-box diagonals)",
    "second_pred_all": "the same map against every labelled pair's second-hand map of the "
                       "object (pairs whose first keypoint is elsewhere count too: a lower "
                       "bound)",
}


def _split_ids(split: str) -> list[str]:
    from bidex_common.objects import list_objects

    return [o.id for o in list_objects(split)]


DEFAULT_DDPM_CHECKPOINT = ROOT / DDPM_CHECKPOINT
JOINT_CHECKPOINT = ROOT / _JOINT_CHECKPOINT


def cmd_train_ddpm(args: argparse.Namespace) -> int:
    import torch

    from bidex.provenance import command_line
    from bidex_baselines.ddpm import (
        DDPMConfig,
        DDPMTrainConfig,
        GraspDiffusion,
        load_grasp_dataset,
        train_ddpm,
    )

    torch.set_num_threads(args.threads)
    dataset = load_grasp_dataset(args.data, _split_ids("seen"))
    if not dataset:
        raise SystemExit(f"error: no valid grasps under {args.data} (run bidex datagen)")
    n = sum(len(e["poses"]) for e in dataset)
    print(f"training the grasp DDPM on {n} valid grasps of {len(dataset)} seen objects")
    steps = DDPMTrainConfig().steps if args.steps is None else args.steps
    out = args.out if args.out is not None else "out/ddpm_train"
    try:
        model = GraspDiffusion(DDPMConfig())
        result = train_ddpm(model, dataset,
                            DDPMTrainConfig(steps=steps, seed=args.seed), out,
                            resume=not args.fresh, command=command_line())  # fmt: skip
    except ValueError as exc:  # corrupt or mismatched last.pt
        raise SystemExit(f"error: {exc}") from None
    print({k: v for k, v in result.items() if not isinstance(v, list)})
    if args.export:
        from bidex_baselines.ddpm import save_ddpm

        provenance = {"command": command_line(), "steps": result.get("step"),
                      "num_grasps": n, "num_objects": len(dataset)}  # fmt: skip
        print(f"exported {save_ddpm(args.export, model, provenance)}")
    return 0


def cmd_build_prior(args: argparse.Namespace) -> int:
    """``bidex train --model prior``: the grasp prior from the seen objects' shards."""
    from bidex.provenance import provenance
    from bidex_affordance.defaults import GRASP_PRIOR
    from bidex_affordance.prior import build_grasp_prior

    seen = _split_ids("seen")
    try:
        prior, summary = build_grasp_prior(args.data, seen, progress=True)
    except ValueError as exc:  # no grasps, an unreadable shard, a shard of another cloud
        raise SystemExit(f"error: {exc}") from None
    out = Path(args.export) if args.export else ROOT / GRASP_PRIOR
    manifest = Path(args.data) / "manifest.json"
    meta = provenance(data_manifest=manifest if manifest.is_file() else None)
    meta["summary"] = summary
    prior.save(out, meta)
    print(f"grasp prior: {summary['records']} hand records from {summary['grasps']} validated "
          f"grasps of {summary['objects']} seen objects -> {out}")  # fmt: skip
    print(f"  {summary['current']} grasps judged under the current protocol, "
          f"{summary['rejudged']} under an older one put through its static test "
          f"({summary['dropped_static']} dropped), {summary['relabelled']} relabelled on "
          "the current clouds")  # fmt: skip
    return 0


def method_keypoints(method, asset, batch: int, seed: int, checkpoint: str | None = None,
                     data: str = "data/affordance") -> np.ndarray:
    """[batch, 2, 3] (right, left) start keypoints of a keypoint method, as `bidex eval`
    starts it: softmax-sampled pairs of its model (``checkpoint``, default the shipped one of
    that model) or, for the oracle, pairs drawn from the object's dataset labels."""
    from bidex_affordance.inference import label_keypoint_pairs, model_keypoint_pairs

    if method.keypoint_source == "labels":
        from bidex_affordance.evaluation import load_label_pairs

        if checkpoint:
            raise SystemExit(f"error: {method.name} starts from dataset labels; --checkpoint "
                             "does not apply to it")  # fmt: skip
        try:
            labels = load_label_pairs(data, [asset.id])
        except ValueError as exc:
            raise SystemExit(f"error: {exc}") from None
        if asset.id not in labels:
            raise SystemExit(f"error: {method.name} starts from dataset labels, and {data} has "
                             f"none for {asset.id} (bidex datagen --objects {asset.id})")
        return label_keypoint_pairs(asset.points, labels[asset.id], batch, seed).keypoints
    defaults = {"model": DEFAULT_CHECKPOINT, "joint-model": JOINT_CHECKPOINT}
    if method.keypoint_source not in defaults:
        raise SystemExit(f"error: {method.name} starts from keypoints of an unknown source "
                         f"{method.keypoint_source!r}")  # fmt: skip
    default = defaults[method.keypoint_source]
    model, _ = _load_model(checkpoint or str(default))
    try:
        return model_keypoint_pairs(model, asset.points, asset.normals, batch,
                                    seed=seed).keypoints  # fmt: skip
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None


def ddpm_init_poses(checkpoint: str | None, asset, batch: int, seed: int):
    from bidex_baselines.ddpm import load_ddpm, sample_grasps

    path = Path(checkpoint or DEFAULT_DDPM_CHECKPOINT)
    if not path.exists():
        raise SystemExit(f"error: no DDPM checkpoint at {path}; train one with "
                         "`bidex train --model ddpm` and pass --checkpoint PATH")  # fmt: skip
    try:
        model, _, _ = load_ddpm(path)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    return sample_grasps(model, asset, batch, seed)


def cmd_train(args: argparse.Namespace) -> int:
    import torch

    from bidex.provenance import command_line
    from bidex_affordance.checkpoint import CheckpointError
    from bidex_affordance.datagen import load_samples
    from bidex_affordance.model import AffordanceConfig, AffordanceNet
    from bidex_affordance.train import TrainConfig, train

    if args.model == "ddpm":
        return cmd_train_ddpm(args)
    if args.model == "prior":
        return cmd_build_prior(args)
    if args.model == "reach":
        from bidex.reach_cmds import cmd_build_reach

        return cmd_build_reach(args)
    torch.set_num_threads(args.threads)
    samples = load_samples(args.data, _split_ids("seen"), second_target=args.second_target)
    if not samples:
        raise SystemExit(f"error: no training samples under {args.data} (run bidex datagen)")
    print(f"training the {args.mode} model on {len(samples)} samples from "
          f"{len({s['object_id'] for s in samples})} seen objects "
          f"(second-hand target: {args.second_target})")  # fmt: skip
    model = AffordanceNet(AffordanceConfig(mode=args.mode))
    steps = 4000 if args.steps is None else args.steps
    # one default folder per mode: a joint run must not resume or overwrite a sequential one
    out = args.out or ("out/affordance_train" if args.mode == "sequential"
                       else f"out/affordance_train_{args.mode}")  # fmt: skip
    config = TrainConfig(steps=steps, seed=args.seed, train_points=args.train_points)
    try:
        result = train(model, samples, config, out,
                       resume=not args.fresh, command=command_line())  # fmt: skip
    except (CheckpointError, FloatingPointError, ValueError) as exc:
        raise SystemExit(f"error: {exc}") from None
    print({k: v for k, v in result.items() if not isinstance(v, list)})
    if args.export:
        from bidex_affordance.checkpoint import save_checkpoint

        # Weights + config + provenance only (no optimiser state): the shipped file stays
        # small and `bidex predict` / the ROS graph load it like any checkpoint.
        provenance = {"kind": "export", "command": command_line(), "step": result["step"],
                      "num_samples": len(samples), "final_loss": result["loss"],
                      "second_target": args.second_target,
                      "objects": sorted({s["object_id"] for s in samples})}  # fmt: skip
        print(f"exported {save_checkpoint(args.export, model, model.config, provenance)}")
    return 0


def _load_model(path: str | None):
    from bidex_affordance.checkpoint import CheckpointError, load_checkpoint

    ckpt = Path(path) if path else DEFAULT_CHECKPOINT
    if not ckpt.exists():
        raise SystemExit(
            f"error: no affordance checkpoint at {ckpt}. Train one with `bidex datagen` then "
            "`bidex train --export PATH`, and pass --checkpoint PATH."
        )
    try:
        model, config, extra = load_checkpoint(ckpt)
    except CheckpointError as exc:  # corrupt, truncated or mismatched: say which and why
        raise SystemExit(f"error: {exc}") from None
    model.eval()
    return model, ckpt


def cmd_predict(args: argparse.Namespace) -> int:
    from bidex.assets import load_asset as _load_asset
    from bidex.provenance import write_json

    model, ckpt = _load_model(args.checkpoint)
    asset = _load_asset(args.object, args.extent)
    import torch

    from bidex_affordance.defaults import DEFAULT_TEMPERATURE

    generator = torch.Generator().manual_seed(args.seed)  # --selection sample: reproducible
    temperature = DEFAULT_TEMPERATURE if args.temperature is None else args.temperature
    try:
        out = model.predict(asset.points, asset.normals, selection=args.selection,
                            temperature=temperature, generator=generator)  # fmt: skip
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    fp, sp = asset.points[out["first_index"]], asset.points[out["second_index"]]
    print(f"{asset.id}: first keypoint #{out['first_index']} at {np.round(fp, 3)}, second "
          f"#{out['second_index']} at {np.round(sp, 3)} ({1e3 * out['seconds']:.0f} ms, {ckpt})")
    if args.png:
        render_prediction(asset, out, args.png)
        print(f"rendered {args.png}")
    write_json(args.json, {"object": asset.id, "checkpoint": str(ckpt),
                           "first_index": out["first_index"], "second_index": out["second_index"],
                           "first_point": fp, "second_point": sp, "seconds": out["seconds"]})
    return 0


def cmd_labels(args: argparse.Namespace) -> int:
    """Print an object's labels (from its dataset shard) and render them to PNG."""
    from bidex.assets import load_asset as _load_asset
    from bidex.provenance import write_json
    from bidex_affordance.datagen import shard_labels
    from bidex_affordance.labels import render_labels

    asset = _load_asset(args.object, None)
    try:
        labels, header = shard_labels(args.data, asset)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    n_valid = len(labels.keypoints)
    print(f"{asset.id}: {n_valid} validated grasps of {header['n_candidates']} candidates, "
          f"{2 * n_valid} (first, second) samples, sigma {labels.sigma:.4f} m, "
          f"{len(np.unique(labels.keypoints))} distinct keypoints")  # fmt: skip
    png = args.png or f"out/labels_{asset.id.replace('/', '_')}.png"
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    render_labels(asset, labels, png, n_pairs=args.pairs, second_target=args.second_target)
    print(f"rendered {png}")
    write_json(args.json, {"object": asset.id, "data": str(args.data), "png": png,
                           "n_candidates": header["n_candidates"], "n_valid": n_valid,
                           "sigma": labels.sigma, "keypoints": labels.keypoints})  # fmt: skip
    return 0


def render_prediction(asset, out: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(asset.points)
    show = np.random.default_rng(0).choice(len(pts), size=min(4000, len(pts)), replace=False)
    fig = plt.figure(figsize=(9, 4.5))
    for k, (key, idx, title) in enumerate((
        ("first_heatmap", out["first_index"], "first hand"),
        ("second_heatmap", out["second_index"], "second hand | first"),
    )):  # fmt: skip
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.scatter(*pts[show].T, c=out[key][show], cmap="inferno", s=2, vmin=0, vmax=1)
        ax.scatter(*pts[[idx]].T, c="cyan", s=60, edgecolors="k")
        if k == 1:
            ax.scatter(*pts[[out["first_index"]]].T, c="lime", s=60, marker="^", edgecolors="k")
        ax.set_box_aspect(np.ptp(pts, axis=0))
        ax.set_axis_off()
        ax.set_title(title)
    fig.suptitle(f"{asset.id}: predicted affordances")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def cmd_eval_table2(args: argparse.Namespace) -> int:
    from bidex.provenance import command_line, repo_relative, write_result
    from bidex_affordance.datagen import load_samples
    from bidex_affordance.metrics import object_bootstrap_ci
    from bidex_affordance.train import evaluate

    model, ckpt = _load_model(args.checkpoint)
    rows = []
    for split in ("unseen", "novel"):
        samples = load_samples(args.data, _split_ids(split), second_target=args.second_target)
        if not samples:
            print(f"no labelled {split} objects under {args.data}; skipping")
            continue
        gt = evaluate(model, samples, "gt", return_rows=True)
        pred = evaluate(model, samples, "pred", pred_target="nearest", return_rows=True)
        pred_all = evaluate(model, samples, "pred", pred_target="own", return_rows=True)
        for setting, res, per in (
            ("first", gt["first"], gt["first_rows"]),
            ("second_gt", gt["second"], gt["second_rows"]),
            ("second_pred", pred["second"], pred["second_rows"]),
            ("second_pred_all", pred_all["second"], pred_all["second_rows"]),
        ):  # fmt: skip
            rows.append({"setting": setting, "split": split, "ap": res["ap"],
                         "ap_ci95": object_bootstrap_ci(per),
                         "iou1": res["iou1"], "iou5": res["iou5"], "auc": res.get("auc"),
                         "aiou": res.get("aiou"), "mse": res.get("mse"),
                         "chance_ap": res.get("chance_ap"),
                         "count": res.get("count")})  # fmt: skip
            if "first_gap" in res:
                rows[-1]["first_gap"] = res["first_gap"]
        rows += label_agreement_rows(args.data, split)
    out = Path(args.json or ("out/table2.json" if args.quick else "results/table2.json"))
    write_result(out, {"checkpoint": repo_relative(ckpt), "second_target": args.second_target,
                       "rows": rows}, [ckpt], Path(args.data) / "manifest.json")  # fmt: skip
    lines = ["| setting | split | AP | AP 95% CI | IoU@1% | IoU@5% | AUC | aIoU | MSE | "
             "chance AP | paper AP / IoU@1% / IoU@5% |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip

    def num(v) -> str:
        return "" if v is None else f"{v:.2f}" if abs(v) >= 0.005 or v == 0 else f"{v:.3f}"

    for r in rows:
        paper = " / ".join(f"{v:.2f}" for v in PAPER_TABLE2.get(r["setting"], ()))
        ci = r.get("ap_ci95")
        cells = [num(r["ap"]), f"{ci[0]:.2f}-{ci[1]:.2f}" if ci else ""]
        cells += [num(r[k]) for k in ("iou1", "iou5", "auc", "aiou", "mse", "chance_ap")]
        lines.append(f"| {r['setting']} | {r['split']} | {' | '.join(cells)} | {paper} |")
    lines += [""] + [f"- `{k}`: {v}" for k, v in TABLE2_SETTINGS.items()]
    halves = [f"{r['split']} {r['grasps_per_half']:.1f}" for r in rows
              if r.get("grasps_per_half")]  # fmt: skip
    if halves:
        lines.append(f"- mean grasps per half (first_split_half): {', '.join(halves)}")
    coverage = [f"{r['split']} {r['coverage']:.2f}" for r in rows if r.get("coverage")]
    if coverage:
        lines.append(f"- pairs with a neighbour (second_neighbours): {', '.join(coverage)}")
    gaps = [f"{r['split']} {r['first_gap']:.3f}" for r in rows if "first_gap" in r]
    if gaps:
        lines.append(f"- mean first_gap: {', '.join(gaps)}")
    lines += ["", "AP / IoU@k% / AUC / aIoU / MSE: bidex_affordance.metrics, means over the "
              "split's objects (second maps: over their samples); chance AP = the fraction of "
              "ground-truth points >= 0.5, the AP of an uninformative map. AP 95% CI: "
              "percentile interval of the same mean when the split's objects are resampled "
              "with replacement (2000 draws; objects, not pairs, are the independent unit).",
              f"Second-hand target of the second_gt / second_pred rows: "
              f"{args.second_target} (bidex_affordance.labels.second_hand_targets); the "
              "second_neighbours row always scores the pair targets.",
              f"Command: `{command_line()}`; checkpoint {repo_relative(ckpt)}."]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def label_agreement_rows(data_dir: str, split: str) -> list[dict]:
    """Table II rows that score the labels against themselves: ``first_split_half``
    (:func:`bidex_affordance.metrics.split_half_agreement`, means over the split's objects
    with at least 4 valid grasps) and ``second_neighbours``
    (:func:`bidex_affordance.metrics.second_neighbour_agreement`, means over the pairs that
    have a neighbour, like the ``second_*`` rows)."""
    from bidex_affordance.metrics import (
        aggregate,
        object_bootstrap_ci,
        second_neighbour_agreement,
        split_half_agreement,
    )

    keys = ("ap", "iou1", "iou5", "auc", "aiou", "mse", "chance_ap")
    halves, pair_rows, n_pairs = [], [], 0
    for oid, points, keypoints, sigma in labelled_objects(data_dir, split):
        res = split_half_agreement(points, keypoints, sigma)
        if res is not None:
            halves.append({k: v for k, v in res.items() if k != "count"} | {"object_id": oid})
        n_pairs += 2 * len(keypoints)
        res = second_neighbour_agreement(points, keypoints, sigma, return_rows=True)
        if res is not None:  # means over pairs, as the second_* rows take them
            pair_rows += [row | {"object_id": oid} for row in res["rows"]]
    first = aggregate(halves) if halves else {"count": 0}
    second = aggregate(pair_rows) if pair_rows else {"count": 0}
    return [{"setting": "first_split_half", "split": split,
             **{k: first.get(k) for k in (*keys, "count", "grasps_per_half")},
             "ap_ci95": object_bootstrap_ci(halves)},
            {"setting": "second_neighbours", "split": split,
             **{k: second.get(k) for k in (*keys, "count")},
             "ap_ci95": object_bootstrap_ci(pair_rows),
             "coverage": second["count"] / n_pairs if n_pairs else None}]  # fmt: skip


LABEL_CURVE_GRASPS = (4, 8, 16, 32, 64, 96, 128)  # grasps per half
LABEL_CURVE_FIXED_MIN = 5  # objects the fixed set of a split's curve needs


def labelled_objects(data_dir: str, split: str):
    """(object id, its 8192 points, keypoint index pairs [G, 2], sigma) of every labelled
    object of ``split``; SystemExit naming the file for an unreadable shard."""
    from bidex_affordance.evaluation import load_labels
    from bidex_common.objects import load_object

    try:
        labels = load_labels(data_dir, _split_ids(split))
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    for oid, (keypoints, sigma) in labels.items():
        yield oid, np.asarray(load_object(oid).points, dtype=np.float32), keypoints, sigma


def cmd_eval_labels(args: argparse.Namespace) -> int:
    """``bidex eval labels``: how far an object's first-hand target reproduces itself as its
    number of validated grasps grows. Per split and k (grasps per half), the split-half AP
    (:func:`bidex_affordance.metrics.split_half_agreement` with ``per_half=k``) over the
    objects with at least 2k grasps; and, for every k up to k* (the largest k that at least
    LABEL_CURVE_FIXED_MIN objects reach), over one fixed set, the objects that reach k*, so
    that part of the curve is not a change of objects. It says whether more candidates per
    object would sharpen the labels (and the Table II targets). No model is involved."""
    from bidex.provenance import command_line, write_result
    from bidex_affordance.metrics import (
        aggregate,
        held_out_agreement,
        object_bootstrap_ci,
        split_half_agreement,
    )
    from bidex_common.objects import list_objects

    splits = [s for s in args.splits.split(",") if s]
    known = {o.split for o in list_objects(None)}
    if not splits or set(splits) - known:
        raise SystemExit(f"error: --splits {args.splits!r}: choose from {sorted(known)}")
    repeats = 8
    rows, grasps_per_object = [], {}
    for split in splits:
        per_k: dict[int, list[dict]] = {k: [] for k in LABEL_CURVE_GRASPS}
        for oid, points, keypoints, sigma in labelled_objects(args.data, split):
            grasps_per_object[oid] = len(keypoints)
            for k in LABEL_CURVE_GRASPS:
                res = split_half_agreement(points, keypoints, sigma, repeats, per_half=k)
                if res is not None:
                    keep = {key: res[key] for key in ("ap", "iou1", "iou5", "chance_ap")}
                    rest = held_out_agreement(points, keypoints, sigma, k, repeats)
                    per_k[k].append(keep | {"rest_ap": rest["ap"], "object_id": oid,
                                            "rest_grasps": rest["predictor_grasps"]})
        if not per_k[LABEL_CURVE_GRASPS[0]]:
            print(f"no {split} object with >= {2 * LABEL_CURVE_GRASPS[0]} validated grasps "
                  f"under {args.data}; skipping")  # fmt: skip
            continue
        enough = [k for k in LABEL_CURVE_GRASPS if len(per_k[k]) >= LABEL_CURVE_FIXED_MIN]
        fixed_k = enough[-1] if enough else 0
        fixed_set = {r["object_id"] for r in per_k[fixed_k]} if fixed_k else set()
        for k in LABEL_CURVE_GRASPS:
            if not per_k[k]:
                continue
            mean = aggregate(per_k[k])
            # every object that reaches fixed_k reaches each smaller k: the same set
            fixed_rows = [r for r in per_k[k] if r["object_id"] in fixed_set] if k <= fixed_k \
                else []  # fmt: skip
            rows.append({"split": split, "grasps_per_half": k, "objects": mean["count"],
                         "ap": mean["ap"], "ap_ci95": object_bootstrap_ci(per_k[k]),
                         "iou1": mean["iou1"], "iou5": mean["iou5"],
                         "chance_ap": mean["chance_ap"], "rest_ap": mean["rest_ap"],
                         "rest_grasps": mean["rest_grasps"],
                         "fixed_objects": len(fixed_rows),
                         "fixed_ap": aggregate(fixed_rows)["ap"] if fixed_rows else None})
    if not rows:
        raise SystemExit(f"error: no object with >= {2 * LABEL_CURVE_GRASPS[0]} validated "
                         f"grasps under {args.data} (run bidex datagen)")
    out = Path(args.json or ("out/label_curve.json" if args.quick else
                             "results/label_curve.json"))  # fmt: skip
    write_result(out, {"rows": rows, "grasps_per_object": grasps_per_object}, [],
                 Path(args.data) / "manifest.json")  # fmt: skip
    lines = ["| split | grasps per half (k) | objects | AP | AP 95% CI | IoU@1% | IoU@5% | "
             "chance AP | fixed set: objects / AP | the rest vs k: AP (mean grasps) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ci = r["ap_ci95"]
        fixed_cell = f"{r['fixed_objects']} / {r['fixed_ap']:.2f}" if r["fixed_objects"] else ""
        lines.append(f"| {r['split']} | {r['grasps_per_half']} | {r['objects']} | {r['ap']:.2f} | "
                     f"{f'{ci[0]:.2f}-{ci[1]:.2f}' if ci else ''} | {r['iou1']:.2f} | "
                     f"{r['iou5']:.2f} | {r['chance_ap']:.2f} | {fixed_cell} | "
                     f"{r['rest_ap']:.2f} ({r['rest_grasps']:.0f}) |")  # fmt: skip
    lines += ["", "The first-hand target (the density of an object's first-hand keypoints) of "
              "k random validated grasps scored against that of k others of the same object "
              f"(AP with the second thresholded at 0.5; {repeats} random splits per object); "
              "means over the objects with >= 2k grasps, and, up to the largest k that at "
              f"least {LABEL_CURVE_FIXED_MIN} objects of the split reach, over the fixed set of "
              "those objects. The rest vs k: the target of all of an object's other grasps "
              "scored against the target of k grasps (held_out_agreement): with many other "
              "grasps, about what a model that knew the object's grasp density would score "
              "against a target of k grasps (Table II's unseen targets hold about 60).",
              f"Command: `{command_line()}`."]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    _plot_label_curve(rows, out.with_suffix(".png"))
    return 0


def _plot_label_curve(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for split in dict.fromkeys(r["split"] for r in rows):
        mine = [r for r in rows if r["split"] == split]
        line, = ax.plot([r["grasps_per_half"] for r in mine], [r["ap"] for r in mine], "o-",
                        label=f"{split} (objects with >= 2k grasps)")  # fmt: skip
        fixed = [r for r in mine if r["fixed_objects"]]
        if fixed:
            ax.plot([r["grasps_per_half"] for r in fixed], [r["fixed_ap"] for r in fixed], "--",
                    color=line.get_color(),
                    label=f"{split}, fixed {fixed[0]['fixed_objects']} objects")  # fmt: skip
    ax.set_xscale("log", base=2)
    ax.set_xlabel("validated grasps per half (k)")
    ax.set_ylabel("split-half AP, first-hand target")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def bench_predict(args: argparse.Namespace) -> dict:
    """Latency of one 8192-point inference including FPS (weights do not change the cost:
    an untrained model of the shipped architecture is used when no checkpoint exists)."""
    import torch

    from bidex_affordance.model import AffordanceConfig, AffordanceNet
    from bidex_common.objects import load_object

    if DEFAULT_CHECKPOINT.exists():
        model, _ = _load_model(None)
    else:
        model = AffordanceNet(AffordanceConfig())
    model.eval()
    asset = load_object("pot/003")
    times = []
    for _ in range(3 if args.quick else 10):
        t0 = time.perf_counter()
        with torch.no_grad():
            model.predict(asset.points, asset.normals)
        times.append(time.perf_counter() - t0)
    ms = sorted(1e3 * t for t in times)
    result = {"points": len(asset.points), "median_ms": round(ms[len(ms) // 2], 1),
              "min_ms": round(ms[0], 1), "threads": torch.get_num_threads(),
              "trained_weights": DEFAULT_CHECKPOINT.exists()}  # fmt: skip
    print(f"affordance inference, 8192 points incl. FPS: median {result['median_ms']} ms")
    return result


__all__ = ["cmd_train", "cmd_predict", "cmd_eval_table2", "bench_predict", "json"]
