"""Execution settings compared on seen objects' trials.

Each variant is a set of ExecutionConfig overrides (``bidex trials --execution``) and, with
the field ``steps``, the refinement budget; every variant runs the sim trial protocol (the same
poses, seeds and stages) with one method on seen objects only, and the table says how many
lifted, with 95 % intervals, and where the others failed.

    .venv/bin/python scripts/tune_execution.py --method ours-reach --variant base \
        --variant palm1:palm_squeeze_m=0.01 --trials 4 --workers 2 \
        --json results/tune_execution.json
"""

from __future__ import annotations

import argparse

from bidex.provenance import provenance, write_json
from bidex.trials import TrialConfig, run_trials, trial_models
from bidex.tuning import parse_variant, seen_trial_objects, trial_variant_row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", nargs="+", default=None, help="seen object ids (default: the "
                   "trial protocol's seen objects)")
    p.add_argument("--method", default="ours-reach")
    p.add_argument("--variant", action="append", required=True,
                   help="name[:field=value,...], fields of ExecutionConfig, steps or "
                   "n_candidates")
    p.add_argument("--trials", type=int, default=4)
    p.add_argument("--first-trial", type=int, default=0,
                   help="the first trial pose (e.g. 4 to check a choice on poses it was not "
                   "made on)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args()
    objects = seen_trial_objects(args.objects)
    table, trials, configs, wall = [], [], {}, 0.0
    for text in args.variant:
        name, overrides = parse_variant(text)
        steps = int(overrides.pop("steps", TrialConfig.steps))
        n_candidates = int(overrides.pop("n_candidates", TrialConfig.n_candidates))
        cfg = TrialConfig(objects=tuple(objects), trials=args.trials, methods=(args.method,),
                          steps=steps, n_candidates=n_candidates, workers=args.workers,
                          first_trial=args.first_trial,
                          execution=tuple(sorted(overrides.items())))  # fmt: skip
        out = run_trials(cfg, log=None)
        recs = [dict(r, variant=name) for r in out["trials"]]
        table.append({**trial_variant_row(name, recs), "steps": steps,
                      "n_candidates": n_candidates, "first_trial": args.first_trial,
                      "execution": dict(cfg.execution)})  # fmt: skip
        trials += recs
        configs[name] = out["config"]
        wall += out["wall_s"]
    write_json(args.json, {"objects": objects, "method": args.method, "table": table,
                           "trials": trials, "configs": configs, "wall_s": round(wall, 1),
                           "provenance": provenance(trial_models(cfg))})  # fmt: skip


if __name__ == "__main__":
    main()
