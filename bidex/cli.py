"""The ``bidex`` command. Subcommands import their libraries lazily so ``bidex --help`` is fast."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from bidex.assets import load_asset as _load_asset
from bidex.paths import repo_path
from bidex.provenance import command_line, write_json  # noqa: F401  (re-exported)

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # the network rule: never off loopback


# --- objects ---------------------------------------------------------------------------------
def cmd_objects(args: argparse.Namespace) -> int:
    from bidex_common.objects import list_objects

    infos = list_objects(args.split, object_set=args.set)
    rows = [info.to_dict() for info in infos]
    width = max([16] + [len(r["id"]) for r in rows])
    print(f"{'id':<{width}} {'category':<10} {'split':<7} {'extent_m':>8} {'mass_kg':>8}")
    for r in rows:
        print(f"{r['id']:<{width}} {r['category']:<10} {r['split']:<7} "
              f"{r['extent_m']:>8.3f} {r['mass_kg']:>8.2f}")  # fmt: skip
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["split"]] = counts.get(r["split"], 0) + 1
    print(f"{len(rows)} objects: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    write_json(args.json, rows)
    if args.render:
        from bidex_common.objects.render import render_contact_sheet

        sheet = render_contact_sheet(args.render, ids=[r["id"] for r in rows])
        print(f"rendered {sheet}")
    return 0


# --- validate --------------------------------------------------------------------------------


def cmd_validate(args: argparse.Namespace) -> int:
    from bidex_common.grasp import BimanualGrasp, GraspError
    from bidex_sim_bridge.validator import ValidationConfig, validate_grasps

    if args.dataset and args.sensitivity:
        return _dataset_sensitivity(args)
    if args.dataset:
        return _validate_dataset(args)
    if not args.grasps:
        raise SystemExit("error: give a grasp file, or --dataset DIR")
    try:
        grasps, _, header = BimanualGrasp.load(args.grasps)
    except (GraspError, FileNotFoundError) as exc:
        raise SystemExit(f"error: {exc}") from None
    object_spec = args.object or header.get("object_id")
    if not object_spec:
        raise SystemExit("error: the grasp file names no object; pass --object ID")
    asset = _load_asset(object_spec, args.extent)
    if args.sensitivity:
        from bidex_sim_bridge.validator import sensitivity

        rows = sensitivity(asset, grasps, ValidationConfig(threads=args.threads))
        _print_sensitivity(rows)
        write_json(args.json, {"object": asset.id, "grasps_file": str(args.grasps),
                               "command": command_line(), "rows": rows})
        return 0
    res = validate_grasps(asset, grasps, ValidationConfig(threads=args.threads))
    summary = {"object": asset.id, "grasps_file": str(args.grasps), **res.summary()}
    for k, v in summary.items():
        print(f"{k:>16}: {v}")
    write_json(args.json, {**summary, "command": command_line(), "grasps": res.rows()})
    return 0


def _print_sensitivity(rows: list[dict]) -> None:
    print(f"{'friction':>8} {'wrist N/m':>10} {'success':>12}")
    for r in rows:
        print(f"{r['friction']:>8} {r['wrist_n_per_m']!s:>10} "
              f"{r['n_success']:>5}/{r['n']:<5} {100 * (r['success_rate'] or 0):5.1f}%")


def _dataset_sensitivity(args: argparse.Namespace) -> int:
    """Success of a seeded sample of a dataset's stored grasps under friction x wrist
    stiffness (bidex_sim_bridge.validator.sensitivity), summed over the objects."""
    import numpy as np
    from tqdm import tqdm

    from bidex.provenance import provenance
    from bidex_common.grasp import BimanualGrasp
    from bidex_sim_bridge.validator import PROTOCOL_VERSION, ValidationConfig, sensitivity

    shards = sorted((Path(args.dataset) / "shards").glob("*.npz"))
    if args.objects:
        wanted = {o.replace("/", "_") for o in args.objects}
        shards = [p for p in shards if p.stem in wanted]
    rng = np.random.default_rng(args.seed)
    if args.limit:
        shards = sorted(rng.choice(shards, size=min(args.limit, len(shards)), replace=False))
    totals: dict[tuple, dict] = {}
    per_object = []
    for path in tqdm(shards, desc="sensitivity", unit="object"):
        with np.load(path, allow_pickle=False) as d:
            if "grasp_joints" not in d.files:
                continue
            import json as _json

            oid = _json.loads(str(d["header"]))["object_id"]
            take = rng.permutation(len(d["grasp_joints"]))[: args.per_object]
            grasps = BimanualGrasp(d["grasp_wrist_pos"][take], d["grasp_wrist_rot"][take],
                                   d["grasp_joints"][take], d["grasp_first_hand"][take],
                                   "object", oid)  # fmt: skip
        rows = sensitivity(_load_asset(oid, None), grasps, ValidationConfig(threads=args.threads))
        per_object.append({"object_id": oid, "rows": rows})
        for r in rows:
            t = totals.setdefault((r["friction"], r["wrist_n_per_m"]),
                                  {"friction": r["friction"], "wrist_n_per_m": r["wrist_n_per_m"],
                                   "n": 0, "n_success": 0})  # fmt: skip
            t["n"] += r["n"]
            t["n_success"] += r["n_success"]
    rows = [{**t, "success_rate": round(t["n_success"] / t["n"], 4) if t["n"] else None}
            for t in totals.values()]
    _print_sensitivity(rows)
    manifest = Path(args.dataset) / "manifest.json"
    write_json(args.json, {"dataset": str(args.dataset), "protocol_version": PROTOCOL_VERSION,
                           "per_object": args.per_object, "rows": rows, "objects": per_object,
                           "provenance": provenance(data_manifest=manifest)})
    return 0


def _validate_dataset(args: argparse.Namespace) -> int:
    """Re-judge a dataset's stored grasps under the current protocol (resumable)."""
    from bidex_affordance.revalidate import revalidate_dataset
    from bidex_sim_bridge.validator import PROTOCOL_VERSION

    try:
        records = revalidate_dataset(args.dataset, workers=args.workers, object_ids=args.objects)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    before = sum(r["n_before"] for r in records)
    after = sum(r["n_after"] for r in records)
    reasons: dict[str, int] = {}
    for r in records:
        for k, n in r.get("reasons", {}).items():
            key = k.split(":")[0]
            reasons[key] = reasons.get(key, 0) + n
    import json

    import numpy as np

    from bidex.provenance import provenance
    from bidex_affordance.revalidate import shard_protocol

    headers = [json.loads(str(np.load(f)["header"]))
               for f in sorted(Path(args.dataset, "shards").glob("*.npz"))]  # fmt: skip
    done = sum(shard_protocol(h) == PROTOCOL_VERSION for h in headers)
    summary = {"dataset": str(args.dataset), "protocol_version": PROTOCOL_VERSION,
               "from_protocol": ", ".join(sorted({r["from_protocol"] for r in records})),
               "objects": len(records), "objects_done": done, "objects_total": len(headers),
               "partial": done < len(headers),
               "grasps_before": before, "grasps_after": after,
               "kept": round(after / before, 4) if before else None,
               "failure_reasons": dict(sorted(reasons.items()))}
    for k, v in summary.items():
        print(f"{k:>16}: {v}")
    manifest = Path(args.dataset) / "manifest.json"
    write_json(args.json, {**summary, "command": command_line(), "objects": records,
                           "provenance": provenance(data_manifest=manifest
                                                    if manifest.is_file() else None)})
    return 0


# --- synth ---------------------------------------------------------------------------------
def cmd_synth(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from bidex_affordance.synthesis import EnergyFilter, method_config_dict, synthesize
    from bidex_refine.methods import get_method
    from bidex_sim_bridge.validator import ValidationConfig

    torch.set_num_threads(args.torch_threads)
    try:
        method = get_method(args.method)
    except KeyError as exc:
        raise SystemExit(f"error: {exc.args[0]}") from None
    steps = method.default_steps if args.steps is None else args.steps
    if steps < 0 or args.batch <= 0:
        raise SystemExit(f"error: need --steps >= 0 and --batch > 0 (got {steps}, {args.batch})")
    keypoints = None
    asset = _load_asset(args.object, args.extent)
    if method.init == "keypoints" and args.keypoints:
        keypoints = np.load(args.keypoints)
    elif method.init == "keypoints":
        from bidex.affordance_cmds import method_keypoints

        keypoints = method_keypoints(method, asset, args.batch, args.seed, args.checkpoint,
                                     args.data)  # fmt: skip
    init_poses = None
    if method.init == "poses":
        from bidex.affordance_cmds import ddpm_init_poses

        init_poses = ddpm_init_poses(args.checkpoint, asset, args.batch, args.seed)
    prior = None
    if method.init == "keypoints" and method.init_config.start == "prior":
        from bidex_affordance.defaults import GRASP_PRIOR
        from bidex_refine.grasp_prior import GraspPrior

        try:
            prior = GraspPrior.load(repo_path(GRASP_PRIOR))
        except ValueError as exc:
            raise SystemExit(f"error: {method.name} starts from the grasp prior: {exc}") from None
    print(f"synthesizing {args.batch} candidates for {asset.id} with {method.name}, "
          f"{steps} steps ({method.description})")  # fmt: skip
    try:
        res = synthesize(asset, method, steps, args.batch, args.seed, keypoints=keypoints,
                         init_poses=init_poses, validation=ValidationConfig(threads=args.threads),
                         energy_filter=EnergyFilter(enabled=not args.no_filter),
                         prior=prior)  # fmt: skip
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    summary = res.summary()
    slug = asset.id.replace("/", "_")
    out = Path(args.out) / f"{slug}__{method.name}__s{steps}_b{args.batch}_seed{args.seed}.npz"
    res.save(out, {"method": method_config_dict(method), "seed": args.seed,
                   "command": command_line()})  # fmt: skip
    for k, v in summary.items():
        print(f"{k:>20}: {v}")
    print(f"saved candidates, energies and verdicts to {out}")
    write_json(args.json, {**summary, "command": command_line(), "grasps_file": str(out)})
    if args.render:
        from bidex_sim_bridge.render import render_grasps

        order = np.argsort(~res.validation.success, kind="stable")[:4]
        titles = [f"#{i} {'valid' if res.validation.success[i] else res.validation.reason[i]}"
                  for i in order]  # fmt: skip
        print(f"rendered {render_grasps(asset, res.grasps[order], args.render, titles)}")
    return 0


# --- datagen -------------------------------------------------------------------------------
def cmd_datagen(args: argparse.Namespace) -> int:
    from bidex_affordance.datagen import DatagenConfig, run_datagen
    from bidex_common.objects import list_objects

    if args.objects:
        known = {o.id for o in list_objects(object_set="all")}
        unknown = [oid for oid in args.objects if oid not in known]
        if unknown:  # before any work: a worker would otherwise fail hours into the run
            raise SystemExit(f"error: unknown object id(s) {', '.join(unknown)} (datagen takes "
                             "library and real ids; `bidex objects --set all` lists them)")
        ids = args.objects
    else:
        ids = [o.id for o in list_objects(args.split, object_set=args.set)]
    if args.limit:
        ids = ids[: args.limit]
    from bidex_refine.methods import get_method

    try:
        method = get_method(args.method)
    except KeyError as exc:
        raise SystemExit(f"error: {exc.args[0]}") from None
    if method.init != "random":  # the dataset is what trains the keypoints and priors
        raise SystemExit(f"error: datagen needs a method that starts from random poses; "
                         f"{args.method!r} starts from {method.init}")  # fmt: skip
    try:
        config = DatagenConfig(method=args.method, steps=args.steps, candidates=args.candidates,
                               chunk=args.chunk, seed=args.seed)  # fmt: skip
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    if config.candidates % config.chunk:
        print(f"warning: --candidates {config.candidates} is not a multiple of --chunk "
              f"{config.chunk}: a later run toward more candidates cannot extend these shards "
              "(a chunk's seed fixes all its candidates) and regenerates them")  # fmt: skip
    if args.plan:
        from bidex_affordance.datagen import plan_datagen

        plan = plan_datagen(args.out, config, ids, args.workers)
        for k, v in plan.items():
            print(f"{k:>18}: {v}")
        write_json(args.json, {"command": command_line(), **plan})
        return 0
    print(f"datagen: {len(ids)} objects x {config.candidates} candidates x {config.steps} "
          f"steps ({config.method}), {args.workers} worker(s), backend {args.backend}, "
          f"config {config.hash()} -> {args.out}")  # fmt: skip
    if args.hours is not None and args.hours <= 0:
        raise SystemExit(f"error: --hours must be positive, got {args.hours}")
    deadline = None if args.hours is None else time.time() + 3600 * args.hours
    try:
        manifest = run_datagen(args.out, config, ids, workers=args.workers,
                               backend=args.backend, address=args.address, deadline=deadline,
                               order=args.order)  # fmt: skip
    except KeyboardInterrupt:
        print(f"\ndatagen: interrupted; every finished chunk is kept in {args.out} (its "
              "manifest lists them): the same command continues from there", file=sys.stderr)
        return 130
    summary = {k: manifest[k] for k in ("objects_planned", "objects_done", "objects_partial",
                                        "objects_failed", "n_candidates", "n_valid",
                                        "compute_s", "config_hash", "generation")}  # fmt: skip
    for k, v in summary.items():
        print(f"{k:>16}: {v}")
    for failure in manifest["failed"]:  # in the manifest too, with the reason
        print(f"{'failed':>16}: {failure['object_id']}: {failure['reason']}")
    left = manifest["objects_planned"] - manifest["objects_done"] - manifest["objects_failed"]
    if deadline is not None and time.time() >= deadline and left:
        print(f"time budget of {args.hours} h used up with {left} object(s) unfinished; "
              "the same command continues them")  # fmt: skip
    write_json(args.json, {"command": command_line(), **summary})
    return 0


# --- eval ------------------------------------------------------------------------------------
def cmd_eval(args: argparse.Namespace) -> int:
    from bidex import affordance_cmds, eval_cmds

    if args.table == "table2":
        return affordance_cmds.cmd_eval_table2(args)
    if args.table == "labels":
        return affordance_cmds.cmd_eval_labels(args)
    return eval_cmds.COMMANDS[args.table](args)


# --- bench -----------------------------------------------------------------------------------
def cmd_bench(args: argparse.Namespace) -> int:
    from bidex import bench

    return bench.run(args)


# --- demo ------------------------------------------------------------------------------------
def cmd_demo(args: argparse.Namespace) -> int:
    from bidex import demo

    return demo.run(args)


# --- launch ----------------------------------------------------------------------------------
def cmd_launch(args: argparse.Namespace) -> int:
    from bidex import launcher

    return launcher.run(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bidex", description="Bimanual dexterous grasping with collaborative affordances."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("objects", help="list/export the object library")
    p.add_argument("--split", choices=["seen", "unseen", "novel"], default=None)
    p.add_argument("--set", choices=["library", "real", "all"], default="library",
                   help="procedural library (default), the real-object set (real/... ids, "
                        "from sweethome3d-furniture), or both")
    p.add_argument("--json", metavar="PATH", help="write the list as JSON")
    p.add_argument("--render", metavar="PNG", help="draw a contact sheet of the listed objects")
    p.set_defaults(func=cmd_objects)

    p = sub.add_parser("validate", help="validate stored grasps in MuJoCo (six gravity "
                       "directions, max penetration)")
    p.add_argument("grasps", nargs="?", help="grasp file (.npz written by bidex synth)")
    p.add_argument("--dataset", type=repo_path, metavar="DIR",
                   help="re-judge every stored grasp of a dataset (bidex datagen) under the "
                   "current protocol; survivors are written back, resumable")
    p.add_argument("--objects", nargs="+", help="--dataset: only these object ids")
    p.add_argument("--workers", type=int, default=2, help="--dataset: processes")
    p.add_argument("--sensitivity", action="store_true",
                   help="success under friction 0.6 / 1.0 x wrist stiffness 1e3 N/m / the "
                   "protocol's weld; with --dataset on a seeded sample, nothing written back")
    p.add_argument("--per-object", type=int, default=8, help="--dataset --sensitivity: grasps "
                   "sampled per object")
    p.add_argument("--limit", type=int, default=0, help="--dataset --sensitivity: a seeded "
                   "sample of this many objects (0: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--object", help="object id or mesh path (default: the file's object)")
    p.add_argument("--extent", type=float, help="largest extent in metres for a mesh path")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", metavar="PATH")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("synth", help="synthesize + validate grasps for one object")
    p.add_argument("--object", required=True, help="library id (see bidex objects) or mesh path")
    p.add_argument("--extent", type=float, help="largest extent in metres for a mesh path")
    p.add_argument("--method", default="bimangrasp",
                   help="bimangrasp | uni2bim | ddpm | ours | ours-uni | ours-joint | oracle")
    p.add_argument("--checkpoint", type=repo_path,
                   help="the method's model (default: ddpm models/ddpm.pt; ours, ours-uni, "
                        "ours-normal models/affordance.pt; ours-joint "
                        "models/affordance_joint.pt)")  # fmt: skip
    p.add_argument("--steps", type=int, default=None, help="optimiser iterations (method default)")
    p.add_argument("--batch", type=int, default=64, help="number of candidate pairs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keypoints", help=".npy [B, 2, 3] (right, left) keypoints for keypoint-init "
                   "methods (default: predicted by the method's model; oracle: drawn from the "
                   "object's dataset labels)")  # fmt: skip
    p.add_argument("--data", default="data/affordance", type=repo_path,
                   help="labelled dataset the oracle's keypoints come from")
    p.add_argument("--no-filter", action="store_true", help="validate every candidate")
    p.add_argument("--threads", type=int, default=2, help="validation rollout threads")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="optimiser threads (1: with a core held by another job, 2 threads "
                        "ran 9.5x slower per step; bidex_refine.refine.DEFAULT_TORCH_THREADS)")
    p.add_argument("--out", default="out/synth", help="folder for the .npz of candidates")
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--render", metavar="PNG", help="picture of up to 4 grasps (valid first)")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("datagen", help="build the affordance dataset (resumable, parallel)")
    p.add_argument("--split", default="seen", choices=["seen", "unseen", "novel"])
    p.add_argument("--set", default="library", choices=["library", "real"],
                   help="the object set --split draws from (bidex objects --set)")  # fmt: skip
    p.add_argument("--objects", nargs="+", help="explicit object ids (default: the split)")
    p.add_argument("--limit", type=int, default=0, help="only the first N objects")
    p.add_argument("--method", default="bimangrasp")
    p.add_argument("--candidates", type=int, default=512,
                   help="candidate pairs per object; a shard with fewer of the same "
                        "generation is extended")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--chunk", type=int, default=32,
                   help="candidates optimised together, and the unit a shard grows by")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--address",
                   help="Ray cluster address (--backend ray); default or 'local': a fresh "
                        "Ray on this machine, bound to loopback")
    p.add_argument("--hours", type=float, default=None,
                   help="time budget: no chunk starts after this many hours (chunks in "
                        "progress finish); a rerun extends the partial shards")
    p.add_argument("--plan", action="store_true",
                   help="only say what the run has left: chunks, and hours at the measured "
                        "cost per chunk (nothing is generated)")
    p.add_argument("--order", choices=["depth", "breadth"], default="depth",
                   help="depth: one object after another; breadth: every object grows by a "
                        "chunk per round (a run cut short by --hours stays balanced)")
    p.add_argument("--out", default="data/affordance")
    p.add_argument("--json", metavar="PATH")
    p.set_defaults(func=cmd_datagen)

    from bidex import affordance_cmds as aff
    from bidex_affordance import SECOND_TARGETS

    p = sub.add_parser("train", help="train the affordance model (or the DDPM baseline, or "
                                     "build the grasp prior of the grasp-ready start)")
    p.add_argument("--model", choices=["affordance", "ddpm", "prior", "reach"],
                   default="affordance",
                   help="prior: the grasp-ready start's records from the seen objects' "
                        "validated grasps, written to --export (default "
                        "models/grasp_prior.npz); reach: the arms' reachability field, "
                        "labelled by the IK filter (default models/reach_field.pt, "
                        "results/reach_field.json, docs/reach_map.png)")  # fmt: skip
    p.add_argument("--data", default="data/affordance", type=repo_path)
    p.add_argument("--out", default=None,
                   help="default out/affordance_train (joint: out/affordance_train_joint) "
                        "or out/ddpm_train")  # fmt: skip
    p.add_argument("--mode", choices=["sequential", "joint"], default="sequential")
    p.add_argument("--steps", type=int, default=None,
                   help="default 4000 (affordance), 6000 (reach)")
    p.add_argument("--samples", type=int, default=None,
                   help="reach: palm poses labelled per arm (default 100000)")
    p.add_argument("--png", metavar="PATH", help="reach: the map picture (default "
                   "docs/reach_map.png)")
    p.add_argument("--json", metavar="PATH", help="reach: the fit's summary (default "
                   "results/reach_field.json)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--fresh", action="store_true", help="ignore an existing last.pt")
    p.add_argument("--train-points", type=int, help="points per cloud in training (default 2048)")
    p.add_argument("--export", metavar="PT", help="also write weights-only checkpoint (shipping)")
    p.add_argument("--second-target", choices=SECOND_TARGETS, default="pair",
                   help="second-hand target: pair (the grasp's own partner) or compatible "
                        "(the partners of every first contact within one sigma)")  # fmt: skip
    p.set_defaults(func=aff.cmd_train)

    p = sub.add_parser("labels", help="an object's affordance labels (dataset shard) to PNG")
    p.add_argument("--object", required=True, help="a library object id")
    p.add_argument("--data", default="data/affordance", type=repo_path,
                   help="labelled dataset (bidex datagen)")
    p.add_argument("--png", metavar="PATH", help="default out/labels_<object>.png")
    p.add_argument("--pairs", type=int, default=3, help="(first, second) pairs to draw")
    p.add_argument("--second-target", choices=SECOND_TARGETS, default="pair",
                   help="the second-hand target to draw (see bidex train --second-target)")
    p.add_argument("--json", metavar="PATH")
    p.set_defaults(func=aff.cmd_labels)

    p = sub.add_parser("predict", help="affordance heatmaps + keypoints for one object")
    p.add_argument("--object", required=True)
    p.add_argument("--extent", type=float)
    p.add_argument("--checkpoint", type=repo_path, help=f"default {aff.DEFAULT_CHECKPOINT}")
    p.add_argument("--selection", choices=["argmax", "sample"], default="argmax")
    p.add_argument("--temperature", type=float, default=None,
                   help="softmax temperature of --selection sample (default: the model's "
                        "DEFAULT_TEMPERATURE, 0.05)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of --selection sample")
    p.add_argument("--png", metavar="PATH")
    p.add_argument("--json", metavar="PATH")
    p.set_defaults(func=aff.cmd_predict)

    from bidex import eval_cmds

    p = sub.add_parser("eval", help="reproduce the paper's tables")
    p.add_argument("table", choices=["table1", "table2", "steps", "table3", "labels", "targets"],
                   help="labels: the first-hand target's split-half agreement vs grasps per "
                        "object (no model); targets: the affordance start's claims with "
                        "intervals, from the stored records (runs nothing)")  # fmt: skip
    p.add_argument("--data", default="data/affordance", type=repo_path,
                   help="labelled dataset (bidex datagen)")
    p.add_argument("--checkpoint", type=repo_path,
                   help=f"affordance checkpoint (default {aff.DEFAULT_CHECKPOINT})")
    p.add_argument("--json", metavar="PATH", help="table2, labels: output JSON")
    p.add_argument("--second-target", choices=SECOND_TARGETS, default="pair",
                   help="table2: the second-hand target the second_* rows score against "
                        "(see bidex train --second-target)")  # fmt: skip
    p.add_argument("--quick", action="store_true",
                   help="tiny end-to-end run (smoke test); output under out/")
    eval_cmds.add_arguments(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("bench", help="performance benchmarks (prints and writes JSON)")
    p.add_argument("what", choices=["validate", "synth", "predict", "graph"])
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--png", metavar="PATH", help="plot path (bench synth)")
    p.add_argument("--batch", type=int, default=16, help="candidates per object (bench synth)")
    p.add_argument("--methods", default="bimangrasp,uni2bim", help="bench synth methods")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (1: a second thread only pays on an idle core)")
    p.add_argument("--skip-step-time", action="store_true", help="bench synth: no step timing")
    p.add_argument("--only-step-time", action="store_true", help="bench synth: step timing only")
    p.add_argument("--merge", nargs="+", metavar="JSON", help="bench synth: merge result files")
    p.add_argument("--object", help="bench graph: library id (default: the demo's object)")
    p.add_argument("--graph-method", default=None,
                   help="bench graph: the requests' method (default: the demo's)")
    p.add_argument("--seeds",
                   help="bench graph: one request per seed, e.g. 0-4 or 0,3 (default: the "
                        "demo's seed)")  # fmt: skip
    p.add_argument("--idle-s", type=float, default=None,
                   help="bench graph: seconds to measure the idle graph's CPU share per node "
                        "before the first request (default 20; 0 with --quick)")  # fmt: skip
    p.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    p.set_defaults(func=cmd_bench)

    from bidex import report

    p = sub.add_parser("report", help="docs/results.md (and the README's headline figures) "
                       "from results/*.json")
    report.add_arguments(p)
    p.set_defaults(func=report.cmd_report)

    from bidex import demo, graph_cmds

    p = sub.add_parser("demo", help="the main job on built-in defaults")
    demo.add_arguments(p)
    p.set_defaults(func=cmd_demo)
    graph_cmds.add_parsers(sub)  # trials (sim trial protocol)

    from bidex import diagnose_cmds, geometry_cmds

    geometry_cmds.add_parser(sub)
    diagnose_cmds.add_parser(sub)

    from bidex import launcher

    p = sub.add_parser("launch", help="start the ROS 2 graph (sim, perception) until Ctrl-C")
    launcher.add_arguments(p)  # --nodes, --domain-id, --config, --respawn, --ready-timeout
    p.set_defaults(func=cmd_launch)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
