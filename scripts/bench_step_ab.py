"""A/B timing of one optimiser step: the working tree against the same tree with chosen files
taken from an older commit, measured alternately in one run (this machine is shared, so
only ratios measured side by side mean anything).

    .venv/bin/python scripts/bench_step_ab.py --old HEAD~1 --rounds 7 --steps 10

Each side is a warm worker process (the bench's set-up: pot/003, bimangrasp, B = 256,
seeded); the parent asks them in turn for ``--steps`` steps and reports per-side medians
(ms per step), their ratio, and how far the two sides' final energies and accept rates
differ after the same seeded run (they must agree: the speed-up may not change results).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bidex", "bidex_common", "bidex_refine", "bidex_affordance", "bidex_sim_bridge",
            "bidex_perception", "bidex_arm_ik")  # fmt: skip
DEFAULT_FILES = ("bidex_refine/optimizer.py", "bidex_refine/energy.py",
                 "bidex_refine/hand_pair.py", "bidex_common/hand_kinematics.py")  # fmt: skip


def _old_tree(rev: str, files: list[str], into: Path) -> Path:
    """A copy of the working tree's packages with ``files`` as they were at ``rev``."""
    into.mkdir(parents=True)
    for pkg in PACKAGES:
        if (ROOT / pkg).is_dir():
            shutil.copytree(ROOT / pkg, into / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    for f in files:
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{f}"], check=True,
                              capture_output=True, text=True).stdout  # fmt: skip
        (into / f).write_text(text)
    return into


def _worker(args: argparse.Namespace) -> None:
    import torch

    torch.set_num_threads(args.threads)
    from bidex_common.objects import load_object
    from bidex_refine.energy import GraspEnergy
    from bidex_refine.hand_pair import HandPair
    from bidex_refine.initializations import initial_state, random_init
    from bidex_refine.methods import get_method
    from bidex_refine.object_model import ObjectModel
    from bidex_refine.optimizer import optimize

    asset = load_object(args.object)
    hands = HandPair()
    pose, idx = initial_state(hands, *random_init(asset, args.batch, 0), 0)
    energy = GraspEnergy(ObjectModel.from_asset(asset), get_method("bimangrasp").energy, hands)
    optimize(energy, pose, idx, 2)  # warm-up
    check = optimize(energy, pose, idx, args.check_steps, seed=0)
    import bidex_refine.hand_pair as module

    print(json.dumps({"energy": check.energy.tolist(), "accept_rate": check.accept_rate,
                      "tree": str(Path(module.__file__).parents[1])}), flush=True)  # fmt: skip
    for line in sys.stdin:
        n = int(line)
        res = optimize(energy, pose, idx, n, seed=1)
        print(json.dumps({"ms": res.wall_s / n * 1e3}), flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--old", default="HEAD", help="commit the old side's files come from")
    p.add_argument("--files", nargs="*", default=list(DEFAULT_FILES),
                   help="paths taken from --old (everything else is the working tree's)")
    p.add_argument("--both", nargs="*", default=[],
                   help="paths both sides take from --old (to hold others' unfinished edits "
                        "out of the comparison)")  # fmt: skip
    p.add_argument("--object", default="pot/003")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--threads", type=int, default=1, help="torch threads of both sides")
    p.add_argument("--old-threads", type=int, help="the old side's torch threads (--threads)")
    p.add_argument("--new-threads", type=int, help="the new side's torch threads (--threads)")
    p.add_argument("--steps", type=int, default=10, help="steps per timed round")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--check-steps", type=int, default=50,
                   help="seeded steps whose results both sides must agree on")
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        _worker(args)
        return 0
    import numpy as np

    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        old_root = _old_tree(args.old, args.files + args.both, Path(tmp) / "old")
        new_root = _old_tree(args.old, args.both, Path(tmp) / "new") if args.both else ROOT
        threads = {"old": args.old_threads or args.threads,
                   "new": args.new_threads or args.threads}  # fmt: skip
        procs = {}
        for side, root in (("old", old_root), ("new", new_root)):
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker",
                   "--object", args.object, "--batch", str(args.batch),
                   "--threads", str(threads[side]),
                   "--check-steps", str(args.check_steps)]  # fmt: skip
            env = {**os.environ, "PYTHONPATH": str(root)}
            procs[side] = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                           text=True, env=env, cwd=ROOT)  # fmt: skip
        checks = {s: json.loads(pr.stdout.readline()) for s, pr in procs.items()}
        times: dict[str, list[float]] = {"old": [], "new": []}
        for r in range(args.rounds):
            for side in (("old", "new") if r % 2 == 0 else ("new", "old")):
                procs[side].stdin.write(f"{args.steps}\n")
                procs[side].stdin.flush()
                times[side].append(json.loads(procs[side].stdout.readline())["ms"])
        for pr in procs.values():
            pr.stdin.close()
            pr.wait()
    e_old, e_new = np.array(checks["old"]["energy"]), np.array(checks["new"]["energy"])
    rel = np.abs(e_new - e_old) / np.maximum(np.abs(e_old), 1e-12)
    med = {s: statistics.median(t) for s, t in times.items()}
    out = {
        "old": args.old, "files": args.files, "both": args.both, "batch": args.batch,
        "threads": threads, "cpu_count": os.cpu_count(),
        "load_average_start_end": [load_start, os.getloadavg()],
        "ms_per_step": {s: [round(x, 1) for x in t] for s, t in times.items()},
        "median_ms": {s: round(m, 1) for s, m in med.items()},
        "speedup": round(med["old"] / med["new"], 2),
        "check_steps": args.check_steps,
        "energy_max_rel_diff": float(rel.max()), "energy_median_rel_diff": float(np.median(rel)),
        "accept_rate": {s: c["accept_rate"] for s, c in checks.items()},
        "trees": {s: c["tree"] for s, c in checks.items()},
    }  # fmt: skip
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
