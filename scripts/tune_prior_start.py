"""Annealing schedules and start settings for the grasp-ready start, compared on seen objects.

Each variant is a keypoint method (default: ours and oracle) with some AnnealingConfig fields
overridden (``init.<field>`` overrides an InitConfig field instead); every variant runs on the
same objects, seeds and start poses as `bidex eval` would run it (the grasp prior never
retrieves the object's own grasps), and is validated at 10, 100 and 1000 steps. Prints a
table and writes every record.

    .venv/bin/python scripts/tune_prior_start.py --objects box/008 pot/009 ... \
        --variant default --variant hot2:temperature=2,step_size=0.002,switch_probability=0.2 \
        --variant rerank:init.prior_rerank=1 --json results/tune_prior_start.json
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from bidex.eval_cmds import labels_on_another_cloud, wilson_interval
from bidex.provenance import provenance, write_json
from bidex.tuning import parse_variant
from bidex_affordance.defaults import AFFORDANCE_CHECKPOINT as CHECKPOINT
from bidex_affordance.defaults import GRASP_PRIOR
from bidex_affordance.evaluation import EvalSettings, InitSources, load_label_pairs, run_object
from bidex_common.objects import list_objects, load_object
from bidex_refine import methods as method_table

ROOT = Path(__file__).resolve().parents[1]
BUDGETS = (10, 100, 1000)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", nargs="+", required=True, help="seen object ids")
    p.add_argument("--methods", default="ours,oracle")
    p.add_argument("--variant", action="append", required=True)
    p.add_argument("--candidates", type=int, default=12)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--checkpoint", default=CHECKPOINT, help="affordance checkpoint")
    p.add_argument("--prior", default=GRASP_PRIOR, help="grasp prior")
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args()
    split_of = {i.id: i.split for i in list_objects(None)}
    bad = [o for o in args.objects if split_of.get(o) != "seen"]
    if bad:
        raise SystemExit(f"error: settings are chosen on seen objects only; not seen: {bad}")

    from bidex_affordance.checkpoint import load_checkpoint
    from bidex_refine.grasp_prior import GraspPrior

    labels = load_label_pairs(ROOT / "data/affordance", args.objects)
    stale = labels_on_another_cloud(ROOT / "data/affordance", sorted(labels))
    if stale and "oracle" in args.methods.split(","):
        raise SystemExit(f"error: the labels of {stale} index another sampling of their clouds; "
                         "the oracle would start off them (bidex validate --dataset relabels)")
    checkpoint, prior = ROOT / args.checkpoint, ROOT / args.prior
    sources = InitSources(model=load_checkpoint(checkpoint)[0], prior=GraspPrior.load(prior),
                          labels=labels)
    variants = [parse_variant(v) for v in args.variant]
    jobs = []
    for base in args.methods.split(","):
        m = method_table.get_method(base)
        for name, overrides in variants:
            full = f"{base}@{name}"
            init = {k.removeprefix("init."): v for k, v in overrides.items()
                    if k.startswith("init.")}  # fmt: skip
            anneal = {k: v for k, v in overrides.items() if not k.startswith("init.")}
            init = {k: type(getattr(m.init_config, k))(v) for k, v in init.items()}
            method_table.METHODS[full] = replace(m, name=full,
                                                 annealing=replace(m.annealing, **anneal),
                                                 init_config=replace(m.init_config, **init))
            jobs += [(full, oid) for oid in args.objects]
    settings = EvalSettings(candidates=args.candidates, seed=args.seed)
    records = []
    for full, oid in tqdm(jobs, desc="tune", unit="run"):
        records += run_object(full, load_object(oid), BUDGETS, settings, sources, "seen")
    rows = []
    print(f"{'variant':<28}" + "".join(f"{b:>16}" for b in BUDGETS))
    for full in dict.fromkeys(r["method"] for r in records):
        cells, row = [], {"variant": full}
        for b in BUDGETS:
            got = [r for r in records if r["method"] == full and r["steps"] == b]
            k, n = sum(r["n_success"] for r in got), sum(r["n"] for r in got)
            lo, hi = wilson_interval(k, n)
            row[str(b)] = {"n_success": k, "n": n, "ci95": [round(lo, 3), round(hi, 3)]}
            cells.append(f"{k:>5}/{n:<4}({100 * k / max(n, 1):4.1f}%)")
        rows.append(row)
        print(f"{full:<28}" + "".join(f"{c:>16}" for c in cells))
    if args.json:
        write_json(args.json, {"variants": dict(variants), "objects": args.objects,
                               "candidates": args.candidates, "seed": args.seed, "rows": rows,
                               "records": records,
                               "provenance": provenance(
                                   checkpoints=[checkpoint, prior],
                                   command="python scripts/tune_prior_start.py "
                                           + " ".join(sys.argv[1:]))})


if __name__ == "__main__":
    main()
