"""A/B of the exact finger-finger energy term (EnergyConfig.w_fingers) on bimangrasp.

Same objects, seeds and starts with the term off (0) and on (100); prints and writes each
run's validated count and failure reasons.

    .venv/bin/python scripts/fingers_term_ab.py STEPS BATCH OBJECT [OBJECT ...] --json PATH
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch

from bidex.provenance import provenance, write_json
from bidex_affordance.synthesis import synthesize
from bidex_common.objects import load_object
from bidex_refine.methods import get_method


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("steps", type=int)
    p.add_argument("batch", type=int)
    p.add_argument("objects", nargs="+")
    p.add_argument("--weights", type=float, nargs="+", default=[0.0, 100.0])
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    for oid in args.objects:
        asset = load_object(oid)
        for w in args.weights:
            method = get_method("bimangrasp")
            method = replace(method, energy=replace(method.energy, w_fingers=w))
            t0 = time.perf_counter()
            s = synthesize(asset, method, args.steps, args.batch, seed=0, progress=False).summary()
            rows.append({"object": oid, "w_fingers": w, "steps": args.steps,
                         "n": s["n_candidates"], "n_success": s["n_success"],
                         "failure_reasons": s["failure_reasons"],
                         "wall_s": round(time.perf_counter() - t0, 1)})
            print(json.dumps(rows[-1]), flush=True)
    write_json(args.json, {"rows": rows, "provenance": provenance()})


if __name__ == "__main__":
    main()
