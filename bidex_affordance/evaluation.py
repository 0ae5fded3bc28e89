"""Refinement evaluation (paper section III, Tables I and III, Fig. 3) as one machinery.

Every method is a configuration in ``bidex_refine.methods``; this module only decides where
each method starts (random hull, predicted keypoints, label keypoints, diffusion samples),
runs the shared optimiser once to the largest budget with snapshots at the smaller ones, and
validates every snapshot with the same MuJoCo protocol. One *record* per (method, object,
budget) holds counts, failure reasons, failure modes and diversity; the tables are views of
the records, so a run of ``table1`` also fills most of ``steps`` and ``table3``.

Failure modes of keypoint-initialised methods (Table III), per failed candidate, in order:

1. ``wrong_region``: its start keypoints lie farther than ``region_tolerance`` (times the
   object's bounding-box diagonal) from every ground-truth valid pair (either hand order),
   i.e. the affordance put a hand where no validated grasp of the dataset has one;
2. ``collision``: the refined grasp penetrates the object or the other hand (validator
   reasons ``penetration`` / ``hand_collision``) or the pre-validation energy filter dropped
   it (contacts off the surface or deep penetration: refinement did not converge);
3. ``slip``: collision-free but the object moves in at least one gravity direction.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from bidex_affordance.inference import (
    DEFAULT_SELECTION,
    DEFAULT_TEMPERATURE,
    KeypointPairs,
    label_keypoint_pairs,
    model_keypoint_pairs,
)
from bidex_affordance.synthesis import EnergyFilter, wrist_diversity
from bidex_refine.energy import GraspEnergy
from bidex_refine.hand_pair import HandPair
from bidex_refine.initializations import (
    initial_state,
    keypoint_init,
    least_colliding,
    random_init,
    start_collision,
)
from bidex_refine.methods import get_method
from bidex_refine.object_model import ObjectModel
from bidex_refine.optimizer import optimize
from bidex_sim_bridge.validator import GraspValidator, ValidationConfig

FAILURE_MODES = ("wrong_region", "collision", "slip")


@dataclass
class InitSources:
    """What the non-random methods start from (loaded once, shared by all objects)."""

    model: object | None = None  # AffordanceNet (sequential) for ours / ours-uni
    joint_model: object | None = None  # AffordanceNet (joint) for ours-joint
    ddpm: object | None = None  # GraspDiffusion for ddpm
    prior: object | None = None  # GraspPrior for the keypoint methods' grasp-ready start
    labels: dict[str, np.ndarray] = field(default_factory=dict)  # object id -> [G, 2] indices
    selection: str = DEFAULT_SELECTION
    temperature: float = DEFAULT_TEMPERATURE

    def missing(self, method: str) -> str | None:
        """Why ``method`` cannot run with these sources (None if it can)."""
        src = get_method(method).keypoint_source
        init = get_method(method).init
        if src == "model" and self.model is None:
            return "no affordance checkpoint (bidex train)"
        if src == "joint-model" and self.joint_model is None:
            return "no joint-ablation checkpoint (bidex train --mode joint)"
        if init == "poses" and self.ddpm is None:
            return "no DDPM checkpoint (bidex train --model ddpm)"
        if (init == "keypoints" and get_method(method).init_config.start == "prior"
                and self.prior is None):
            return "no grasp prior (bidex train --model prior)"
        return None


@dataclass(frozen=True)
class EvalSettings:
    candidates: int = 10  # pairs per object and method (the same for every method)
    seed: int = 1
    # torch and MuJoCo rollout threads; one (see bidex_refine.refine.DEFAULT_TORCH_THREADS):
    # run one process per core instead, they share the record store
    threads: int = 1
    region_tolerance: float = 0.1  # x bbox diagonal (2 sigma of the label heatmaps)


def start_poses(method_name: str, asset, n: int, seed: int, sources: InitSources
                ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray,
                           KeypointPairs | None]:  # fmt: skip
    """(wrist_pos, wrist_rot, joints), first_hand [n], keypoint pairs (or None)."""
    method = get_method(method_name)
    why = sources.missing(method_name)
    if why:
        raise ValueError(f"method {method_name!r} cannot run: {why}")
    if method.init == "random":
        return random_init(asset, n, seed, method.init_config), np.zeros(n, np.int64), None
    if method.init == "poses":  # sources.ddpm: a bidex_baselines.ddpm.GraspDiffusion
        return sources.ddpm.sample(asset, n, seed), np.zeros(n, np.int64), None
    if method.keypoint_source == "labels":
        if asset.id not in sources.labels:
            raise ValueError(f"oracle needs ground-truth labels for {asset.id} (bidex datagen)")
        pairs = label_keypoint_pairs(asset.points, sources.labels[asset.id], n, seed)
    else:
        model = sources.model if method.keypoint_source == "model" else sources.joint_model
        pairs = model_keypoint_pairs(model, asset.points, asset.normals, n, sources.selection,
                                     sources.temperature, seed)  # fmt: skip
    # never retrieve the object's own grasps: a seen object used to choose settings is then
    # started as an unseen one would be
    start = keypoint_init(asset, pairs.keypoints, seed, method.init_config, sources.prior,
                          exclude_object=asset.id)  # fmt: skip
    return start, pairs.first_hand, pairs


@dataclass
class PreparedRun:
    """A method's start on one object, ready for :func:`bidex_refine.optimizer.optimize`."""

    hands: HandPair
    energy: GraspEnergy
    pose: torch.Tensor  # [B, 2, 31]
    contact_idx: torch.Tensor  # [B, 2, K]
    first_hand: np.ndarray  # [B]
    pairs: KeypointPairs | None


def prepare_run(method_name: str, asset, settings: EvalSettings, sources: InitSources
                ) -> PreparedRun:  # fmt: skip
    """Start poses, active contacts and the energy of ``method_name`` on ``asset``."""
    method = get_method(method_name)
    n, seed = settings.candidates, settings.seed
    pool = method.init_config.start_pool if method.init == "keypoints" else 1
    (pos, rot, q), first_hand, pairs = start_poses(method_name, asset, n * pool, seed, sources)
    hands = HandPair()
    obj = ObjectModel.from_asset(asset)
    nearest = method.init_config.contacts == "nearest"
    pose, idx = initial_state(hands, pos, rot, q, seed,
                              obj.signed_distance if nearest else None)  # fmt: skip
    energy = GraspEnergy(obj, method.energy, hands)
    if pool > 1:
        keep = least_colliding(start_collision(energy, pose, idx), n)
        pose, idx, first_hand = pose[keep], idx[keep], first_hand[keep]
        pairs = pairs.take(keep) if pairs is not None else None
    return PreparedRun(hands, energy, pose, idx, first_hand, pairs)


def classify_failures(asset, reasons: Sequence[str], pairs: KeypointPairs | None,
                      label_pairs: np.ndarray | None, tolerance: float) -> dict[str, int]:
    """Counts of FAILURE_MODES over the failed candidates (see the module docstring);
    without start keypoints or labels the region test is skipped."""
    counts = dict.fromkeys(FAILURE_MODES, 0)
    far = np.zeros(len(reasons), dtype=bool)
    if pairs is not None and label_pairs is not None and len(label_pairs):
        pts = np.asarray(asset.points, dtype=np.float64)
        gt = pts[np.asarray(label_pairs)]  # [G, 2, 3] (right, left)
        gt = np.concatenate([gt, gt[:, ::-1]])  # either hand order is a cooperative pair
        d = np.linalg.norm(pairs.keypoints[:, None] - gt[None], axis=-1).max(-1)  # [B, 2G]
        far = d.min(1) > tolerance * asset.bbox_diagonal
    for i, reason in enumerate(reasons):
        if not reason:
            continue
        if far[i]:
            counts["wrong_region"] += 1
        elif reason.startswith("slip"):
            counts["slip"] += 1
        else:  # penetration, hand_collision, energy_filter, invalid:*
            counts["collision"] += 1
    return counts


def run_object(method_name: str, asset, budgets: Sequence[int], settings: EvalSettings,
               sources: InitSources, split: str = "", progress: bool = False) -> list[dict]:
    """Optimise ``settings.candidates`` pairs of ``method_name`` on ``asset`` once to
    ``max(budgets)`` steps and validate the snapshot at every budget -> one record each."""
    budgets = tuple(sorted({int(b) for b in budgets}))
    if not budgets or budgets[0] <= 0:
        raise ValueError(f"budgets must be positive step counts, got {budgets}")
    torch.set_num_threads(settings.threads)
    method = get_method(method_name)
    seed = settings.seed
    c0, t0 = time.process_time(), time.perf_counter()
    run = prepare_run(method_name, asset, settings, sources)
    hands, energy, first_hand, pairs = run.hands, run.energy, run.first_hand, run.pairs
    res = optimize(energy, run.pose, run.contact_idx, budgets[-1], method.annealing, seed=seed,
                   snapshot_steps=budgets, progress=progress)  # fmt: skip
    opt_cpu, opt_wall = time.process_time() - c0, time.perf_counter() - t0
    validator = GraspValidator(asset, ValidationConfig(threads=settings.threads))
    label_pairs = sources.labels.get(asset.id)
    records = []
    for k in budgets:
        c1 = time.process_time()
        snap_pose, snap_idx = res.snapshots[k]
        grasps = hands.to_grasp(snap_pose, first_hand, asset.id)
        with torch.no_grad():
            passed = EnergyFilter().passes(energy.terms(snap_pose, snap_idx))
        v = validator.validate(grasps, skip=[None if ok else "energy_filter" for ok in passed])
        record = {
            "method": method_name, "object": asset.id, "category": asset.category,
            "split": split, "steps": k, "n": len(v), "n_success": v.n_success,
            "reasons": v.summary()["failure_reasons"],
            "diversity_m": round(wrist_diversity(grasps), 4),
            "valid_diversity_m": round(wrist_diversity(grasps, v.success), 4),
            "cpu_s": round(opt_cpu * k / budgets[-1] + time.process_time() - c1, 2),
            "wall_s": round(opt_wall * k / budgets[-1], 2),
            "seed": seed,
        }
        if pairs is not None:
            record["failure_modes"] = classify_failures(asset, v.reason, pairs, label_pairs,
                                                        settings.region_tolerance)  # fmt: skip
        records.append(record)
    return records


def aggregate(records: Sequence[dict], method: str, steps: int,
              split: str | None = None, category: str | None = None) -> dict | None:  # fmt: skip
    """Pooled success (and mean diversities, summed failure modes) over matching records."""
    rows = [r for r in records if r["method"] == method and r["steps"] == steps
            and (split is None or r["split"] == split)
            and (category is None or r["category"] == category)]  # fmt: skip
    if not rows:
        return None
    n = sum(r["n"] for r in rows)
    s = sum(r["n_success"] for r in rows)
    out = {"method": method, "steps": steps, "split": split, "category": category,
           "n_objects": len(rows), "n": n, "n_success": s,
           "success_rate": round(s / n, 4) if n else 0.0,
           "diversity_m": round(float(np.mean([r["diversity_m"] for r in rows])), 4),
           "cpu_s_per_object": round(float(np.mean([r["cpu_s"] for r in rows])), 1)}  # fmt: skip
    if all("failure_modes" in r for r in rows):
        out["failure_modes"] = {m: sum(r["failure_modes"][m] for r in rows)
                                for m in FAILURE_MODES}  # fmt: skip
    return out


def load_label_pairs(data_dir: str | Path, object_ids: Sequence[str]) -> dict[str, np.ndarray]:
    """Ground-truth (right, left) keypoint index pairs per labelled object (from the shards)."""
    return {oid: kp for oid, (kp, _) in load_labels(data_dir, object_ids).items()}


def load_labels(data_dir: str | Path, object_ids: Sequence[str]
                ) -> dict[str, tuple[np.ndarray, float]]:  # fmt: skip
    """(keypoint index pairs [G, 2], heatmap sigma) per labelled object (from the shards):
    objects without a shard or without a validated grasp are left out; an unreadable shard of
    a wanted object, or one of another object, is a ValueError naming the file."""
    from bidex_affordance.datagen import read_shard_labels, shard_path

    out: dict[str, tuple[np.ndarray, float]] = {}
    for oid in dict.fromkeys(object_ids):
        path = shard_path(Path(data_dir), oid)
        if path.is_file():
            header, keypoints, sigma = read_shard_labels(path)
            if header.get("object_id") != oid:
                raise ValueError(f"shard {path} holds {header.get('object_id')!r}, not {oid!r}")
            if keypoints is not None:
                out[oid] = (keypoints, sigma)
    return out
