"""``bidex train --model reach``: the arms' reachability field (bidex_arm_ik.reach_field)."""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, replace
from pathlib import Path

from bidex.paths import ROOT
from bidex.provenance import provenance, write_json

#: the picture of the shipped field, next to the docs that show it
REACH_MAP_PNG = "docs/reach_map.png"


def cmd_build_reach(args: argparse.Namespace) -> int:
    """Label palm poses with the IK filter's single-arm check, fit the field, save it with its
    held-out agreement (``--json``, default results/reach_field.json) and a map PNG."""
    import torch

    from bidex_arm_ik.reach_field import REACH_FIELD, ReachFieldConfig, build_field, reach_map_png

    torch.set_num_threads(max(int(args.threads), 1))
    config = ReachFieldConfig(seed=args.seed)
    if args.samples:  # pairs: 0.3 per arm pose, as the defaults
        config = replace(config, samples_per_arm=int(args.samples),
                         pair_samples=int(0.3 * args.samples))  # fmt: skip
    if args.steps:
        config = replace(config, train_steps=int(args.steps))
    t0 = time.perf_counter()
    field, fit, _ = build_field(config, workers=max(int(args.threads), 1), progress=True)
    out = Path(args.export) if args.export else ROOT / REACH_FIELD
    meta = dict(field.meta, config=asdict(config), wall_s=round(time.perf_counter() - t0, 1),
                provenance=provenance())  # fmt: skip
    field.save(out, meta)
    print(f"reachability field -> {out} ({fit.n_train} training poses, {fit.n_holdout} held "
          f"out, {meta['wall_s']:.0f} s)")  # fmt: skip
    for part in fit.accuracy:
        what = ("pairs (each arm reaching its pose): arms clear of each other" if part == "pair"
                else f"{part} arm: drawn poses reachable")  # fmt: skip
        print(f"  {what} {fit.reachable_share[part]:.1%}; held-out accuracy "
              f"{fit.accuracy[part]:.1%} (unreachable called reachable "
              f"{fit.false_reachable[part]:.1%}, reachable called unreachable "
              f"{fit.false_unreachable[part]:.1%})")  # fmt: skip
    png = Path(args.png) if args.png else (ROOT / REACH_MAP_PNG if not args.export
                                            else out.with_suffix(".png"))  # fmt: skip
    print(f"wrote {reach_map_png(field, png)}")
    json_path = args.json or (None if args.export else ROOT / "results/reach_field.json")
    write_json(json_path, {"fit": asdict(fit), "config": asdict(config),
                           "arm_fingerprint": field.meta["arm_fingerprint"],
                           "wall_s": meta["wall_s"], "field": str(out), "png": str(png),
                           "provenance": provenance([out])})  # fmt: skip
    return 0
