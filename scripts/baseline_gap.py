"""How much of BimanGrasp's higher success on the real meshes object size and mass explain.

Reads BimanGrasp@10K's per-object success from the procedural record store
(results/eval_records.json) and the real set's (results/real/eval_records.json), fits
success = a + b * extent + c * mass on the procedural unseen objects, and predicts the real
unseen objects' mean success from their own extents and masses (the manifests': no geometry is
built), with a 95 % interval from resampling the procedural objects. Prints and writes JSON.

    .venv/bin/python scripts/baseline_gap.py --json results/real/baseline_gap.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bidex.provenance import provenance, write_json
from bidex_common.objects import list_objects

ROOT = Path(__file__).resolve().parents[1]
STORES = {"procedural": ROOT / "results/eval_records.json",
          "real": ROOT / "results/real/eval_records.json"}  # fmt: skip


def per_object(store: Path, candidates: int, steps: int) -> dict[str, float]:
    """BimanGrasp's success rate per unseen object at ``steps``, ``candidates`` per object."""
    records = json.loads(store.read_text())["records"]
    return {r["object"]: r["n_success"] / r["n"] for r in records
            if r["method"] == "bimangrasp" and r["steps"] == steps and r["n"] == candidates
            and r["split"] == "unseen"}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args()
    info = {o.id: o for o in list_objects(None, object_set="all")}
    sets = {}
    for name, store in STORES.items():
        rates = per_object(store, args.candidates, args.steps)
        ids = sorted(rates)
        sets[name] = {"objects": ids, "rate": np.array([rates[i] for i in ids]),
                      "x": np.array([[1.0, info[i].extent_m, info[i].mass_kg] for i in ids])}
    proc, real = sets["procedural"], sets["real"]
    coef, *_ = np.linalg.lstsq(proc["x"], proc["rate"], rcond=None)
    predicted = float((real["x"] @ coef).mean())
    rng = np.random.default_rng(0)
    boot = []
    for _ in range(2000):
        i = rng.integers(len(proc["rate"]), size=len(proc["rate"]))
        c, *_ = np.linalg.lstsq(proc["x"][i], proc["rate"][i], rcond=None)
        boot.append(float((real["x"] @ c).mean()))
    out = {
        "fit": {"intercept": float(coef[0]), "per_m_extent": float(coef[1]),
                "per_kg_mass": float(coef[2])},
        "procedural": {"n_objects": len(proc["objects"]), "mean_rate": float(proc["rate"].mean()),
                       "median_extent_m": float(np.median(proc["x"][:, 1])),
                       "median_mass_kg": float(np.median(proc["x"][:, 2]))},
        "real": {"n_objects": len(real["objects"]), "mean_rate": float(real["rate"].mean()),
                 "median_extent_m": float(np.median(real["x"][:, 1])),
                 "median_mass_kg": float(np.median(real["x"][:, 2])),
                 "predicted_from_extent_and_mass": predicted,
                 "predicted_ci95": [float(v) for v in np.percentile(boot, [2.5, 97.5])]},
        "correlation_with_rate": {
            key: float(np.corrcoef(np.r_[proc["rate"], real["rate"]],
                                   np.r_[proc["x"][:, k], real["x"][:, k]])[0, 1])
            for k, key in ((1, "extent_m"), (2, "mass_kg"))},
        "steps": args.steps, "candidates": args.candidates,
    }  # fmt: skip
    print(json.dumps(out, indent=1))
    if args.json:
        write_json(args.json, {**out, "provenance": provenance(
            command="python scripts/baseline_gap.py " + " ".join(sys.argv[1:]))})


if __name__ == "__main__":
    main()
