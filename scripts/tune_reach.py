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
from collections import Counter
from dataclasses import asdict, replace

from bidex.eval_cmds import wilson_interval
from bidex.provenance import provenance, write_json
from bidex.trials import ARM_STAGES, TRIAL_OBJECTS, TrialConfig, run_trials
from bidex.tuning import parse_variant
from bidex_arm_ik.reach_field import REACH_FIELD
from bidex_common.objects import list_objects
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
    split_of = {i.id: i.split for i in list_objects(None)}
    objects = args.objects or [o for o in TRIAL_OBJECTS if split_of.get(o) == "seen"]
    bad = [o for o in objects if split_of.get(o) != "seen"]
    if bad:
        raise SystemExit(f"error: settings are chosen on seen objects only; not seen: {bad}")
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
        recs = [r for r in out["trials"] if r["method"] == name]
        ok = sum(r["success"] for r in recs)
        stages = Counter(r["stage"] for r in recs if not r["success"])
        arm = sum(stages[s] for s in ARM_STAGES)
        lo, hi = wilson_interval(ok, len(recs))
        table.append({"variant": name, "reach": asdict(METHODS[name].reach), "trials": len(recs),
                      "successes": ok, "interval95": [lo, hi], "arm_failures": arm,
                      "failures_by_stage": dict(stages)})  # fmt: skip
        print(f"{name:28s} {ok:3d}/{len(recs)} lifted [{lo:.0%}-{hi:.0%}], arm failures {arm}, "
              f"{dict(stages)}")  # fmt: skip
    write_json(args.json, {"objects": objects, "table": table, "trials": out["trials"],
                           "config": out["config"], "wall_s": out["wall_s"],
                           "provenance": provenance([cfg.checkpoint, REACH_FIELD,
                                                     "models/grasp_prior.npz"])})  # fmt: skip


if __name__ == "__main__":
    main()
