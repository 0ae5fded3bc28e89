"""Settings of ``ours-reach`` (the arms in generation) compared on seen objects' trials.

Each variant is ``ours-reach`` with its ReachConfig fields overridden; every variant runs the
sim trial protocol (``bidex trials``: the same poses, seeds and stages) on seen objects only,
and the table says how many lifted and how many failed at the arms (IK filter, plan, pre-grasp,
approach). The variants run in this process (``--workers`` is not used: variants are
registered here, not in worker processes).

    .venv/bin/python scripts/tune_reach.py --variant w2:weight=2,oversample=4 \
        --variant sel:weight=0,oversample=4 --trials 4 --json results/tune_reach.json
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, replace

from bidex.provenance import provenance, write_json
from bidex.trials import TrialConfig, run_trials
from bidex.tuning import parse_variant, seen_trial_objects, trial_variant_row
from bidex_arm_ik.reach_field import REACH_FIELD
from bidex_refine.methods import METHODS
from bidex_refine.reach import ReachConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", nargs="+", default=None, help="seen object ids (default: the "
                   "trial protocol's seen objects)")
    p.add_argument("--variant", action="append", required=True)
    p.add_argument("--trials", type=int, default=4)
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args()
    objects = seen_trial_objects(args.objects)
    base = METHODS["ours-reach"]
    names = []
    for text in args.variant:
        name, overrides = parse_variant(text)
        reach = ReachConfig(**{k: (int(v) if k == "oversample" else v)
                               for k, v in overrides.items()})  # fmt: skip
        method = f"ours-reach:{name}"
        METHODS[method] = replace(base, name=method, reach=reach)
        names.append(method)
    cfg = TrialConfig(objects=tuple(objects), trials=args.trials, methods=tuple(names))
    out = run_trials(cfg)
    table = []
    for name in names:
        row = trial_variant_row(name, [r for r in out["trials"] if r["method"] == name])
        table.append({**row, "reach": asdict(METHODS[name].reach)})
    write_json(args.json, {"objects": objects, "table": table, "trials": out["trials"],
                           "config": out["config"], "wall_s": out["wall_s"],
                           "provenance": provenance([cfg.checkpoint, REACH_FIELD,
                                                     "models/grasp_prior.npz"])})  # fmt: skip


if __name__ == "__main__":
    main()
