"""Why do refined starts fail? Per-candidate state of one method on one object over steps.

For a method's start (step 0) and each snapshot budget this records, per candidate pair:

- ``palm_sdf_m`` [right, left]: the optimiser's signed distance (positive outside) of each
  palm centre (:func:`bidex_refine.initializations.palm_center_local` in the wrist frame);
- ``contact_sdf_m`` [2][K]: the signed distance of each active contact point;
- ``terms``: every unweighted energy term, summed over both hands; ``dominant_term``: the
  term with the largest *weighted* share of the pair's energy;
- ``filter_passed`` / ``filter_failure``: the pre-validation :class:`EnergyFilter` verdict and,
  when it fails, which of its conditions (``dis``, ``pen`` or ``dis+pen``);
- ``valid`` / ``reason``: the MuJoCo validator's verdict, run exactly as
  :func:`bidex_affordance.evaluation.run_object` runs it (filtered-out candidates are not
  simulated and carry the reason ``energy_filter``);
- ``blocking``: for a failed candidate, what stops it: the validator's reason when it ran
  (``slip:<dir>`` collapsed to ``slip``), else ``filter:<condition>``;
- ``start``: the start's palm distance and, for keypoint methods, the angles between the
  palm's approach (the wrist frame's -y axis), the inward surface normal at the hand's
  keypoint and the ray from the keypoint to the centre of mass, the keypoint's depth below
  the object's convex hull, and the keypoint itself (repeated on every row, so rows at any
  budget can be grouped by how they started).

ROS-free; the tool behind ``bidex diagnose``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from bidex_affordance.evaluation import EvalSettings, InitSources, PreparedRun, prepare_run
from bidex_affordance.synthesis import EnergyFilter
from bidex_common.hand import SIDES
from bidex_refine.hand_pair import HandPair
from bidex_refine.initializations import palm_center_local
from bidex_refine.methods import get_method
from bidex_refine.optimizer import optimize
from bidex_sim_bridge.validator import GraspValidator, ValidationConfig

#: the angle below which a start counts as facing the surface (summary's start groups)
FACING_DEG = 45.0
#: label density (the first-hand target, max 1) at or above which a start keypoint counts as
#: lying in a commonly grasped region
DENSE_LABELS = 0.5


@dataclass(frozen=True)
class DiagnosisConfig:
    candidates: int = 16  # pairs per method and object
    steps: tuple[int, ...] = (10, 100, 1000)  # snapshot budgets (step 0, the start, is added)
    seed: int = 1
    threads: int = 1  # torch and validator threads (the machine is shared)
    energy_filter: EnergyFilter = field(default_factory=EnergyFilter)

    def budgets(self) -> tuple[int, ...]:
        """The snapshot budgets with the start: sorted, unique, 0 first."""
        out = tuple(sorted({0, *(int(s) for s in self.steps)}))
        if out[0] < 0 or len(out) < 2:
            raise ValueError(f"steps must be positive step counts, got {self.steps}")
        return out


@dataclass
class ObjectDiagnosis:
    """One method on one object: the JSON rows, and the poses behind them (for renders)."""

    method: str
    object_id: str
    rows: list[dict]  # one per (budget, candidate), JSON-serialisable
    poses: dict[int, np.ndarray]  # budget -> [B, 2, 31] packed poses
    first_hand: np.ndarray  # [B]


def palm_centres(hands: HandPair, pose: torch.Tensor) -> np.ndarray:
    """[B, 2, 3] palm centres in the object frame for packed poses [B, 2, 31]."""
    trans, rot, _ = hands.split(pose.detach().double())
    local = torch.as_tensor(np.stack([palm_center_local(s) for s in SIDES]), dtype=torch.float64)
    return (trans + (rot @ local[None, :, :, None])[..., 0]).numpy()


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def start_angles(asset, keypoints: np.ndarray, pose: torch.Tensor,
                 hands: HandPair) -> dict[str, np.ndarray]:  # fmt: skip
    """Angles (degrees, [B, 2]) at a keypoint start: the palm approach (-y of the wrist)
    against the inward normal at the keypoint (0 = facing the surface square on), the ray
    keypoint -> centre of mass against that normal (what the paper's start follows: large
    where the surface does not face the centre), and the approach against the ray; with the
    keypoints' depth below the convex hull [B, 2] (m) and the keypoints [B, 2, 3]."""
    _, rot, _ = hands.split(pose.detach().double())
    approach = -rot[..., :, 1].numpy()  # [B, 2, 3]: column y of the wrist rotation, negated
    points = np.asarray(asset.points, dtype=float)
    nearest = cKDTree(points).query(keypoints.reshape(-1, 3))[1]
    inward = -np.asarray(asset.normals, dtype=float)[nearest].reshape(keypoints.shape)
    ray = np.asarray(asset.com, dtype=float) - keypoints
    # how deep in a concavity (a handle's inside, under a rim or lid) the keypoint sits: there
    # the ray to the centre of mass need not point into the surface at all
    hull = asset.mesh.convex_hull
    _, depth, _ = trimesh.proximity.closest_point(hull, keypoints.reshape(-1, 3))
    return {"approach_vs_normal_deg": _angle_deg(approach, inward),
            "ray_vs_normal_deg": _angle_deg(ray, inward),
            "approach_vs_ray_deg": _angle_deg(approach, ray),
            "keypoint_hull_depth_m": depth.reshape(keypoints.shape[:2]),
            "keypoint_m": keypoints}  # fmt: skip


def label_density(asset, label_pairs: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """[B, 2] how commonly the validated grasps of the object's labels touch each start
    keypoint: the object's multi-centre first-hand target (every label keypoint a Gaussian
    centre, normalised to a maximum of 1) at the keypoint. Near 1: a region most grasps use;
    near 0: a region few or none do."""
    from bidex_affordance.labels import SIGMA_FACTOR, first_hand_target

    points = np.asarray(asset.points, dtype=float)
    target = first_hand_target(points, label_pairs, SIGMA_FACTOR * asset.bbox_diagonal)
    nearest = cKDTree(points).query(keypoints.reshape(-1, 3))[1]
    return target[nearest].reshape(keypoints.shape[:2])


def filter_failures(terms: dict[str, torch.Tensor],
                    energy_filter: EnergyFilter) -> list[str | None]:  # fmt: skip
    """Per candidate, which EnergyFilter condition fails (``dis``, ``pen``, ``dis+pen``) or
    None when it passes; the same sums and thresholds as :meth:`EnergyFilter.passes`."""
    if not energy_filter.enabled:
        return [None] * terms["dis"].shape[0]
    dis = terms["dis"].sum(-1).numpy() > energy_filter.max_dis
    pen = terms["pen"].sum(-1).numpy() > energy_filter.max_pen
    names = {(True, True): "dis+pen", (True, False): "dis", (False, True): "pen"}
    return [names.get((bool(d), bool(p))) for d, p in zip(dis, pen, strict=True)]


def blocking_term(reason: str) -> str | None:
    """What blocks a failed candidate, from its validator reason (None: it is valid)."""
    if not reason:
        return None
    if reason.startswith("slip"):
        return "slip"
    if reason.startswith("invalid"):
        return "invalid"
    return reason


def _rounded(a: np.ndarray, digits: int = 5) -> list:
    return np.round(np.asarray(a, dtype=float), digits).tolist()


def diagnose_object(method_name: str, asset, sources: InitSources,
                    config: DiagnosisConfig = DiagnosisConfig(),
                    progress: bool = False) -> ObjectDiagnosis:  # fmt: skip
    """Run ``method_name`` on ``asset`` once to the largest budget (snapshots at the others)
    and record every candidate's state at the start and each budget (module docstring)."""
    torch.set_num_threads(config.threads)
    method = get_method(method_name)
    budgets = config.budgets()
    settings = EvalSettings(candidates=config.candidates, seed=config.seed,
                            threads=config.threads)  # fmt: skip
    run = prepare_run(method_name, asset, settings, sources)
    res = optimize(run.energy, run.pose, run.contact_idx, budgets[-1], method.annealing,
                   seed=config.seed, snapshot_steps=budgets, progress=progress)  # fmt: skip
    validator = GraspValidator(asset, ValidationConfig(threads=config.threads))
    start: dict[str, np.ndarray] = {"palm_sdf_m": _palm_sdf(run, run.pose)}
    if run.pairs is not None:
        start.update(start_angles(asset, run.pairs.keypoints, run.pose, run.hands))
        if asset.id in sources.labels:
            start["keypoint_label_density"] = label_density(asset, sources.labels[asset.id],
                                                            run.pairs.keypoints)  # fmt: skip
    weights = {name: getattr(run.energy.config, f"w_{name}") for name in ("dis", "pen", "spen",
               "joints", "fc", "hand_hand", "fingers", "table", "vew")}  # fmt: skip
    rows: list[dict] = []
    poses: dict[int, np.ndarray] = {}
    for k in budgets:
        pose, idx = res.snapshots[k]
        poses[k] = pose.detach().numpy().copy()
        with torch.no_grad():
            terms = run.energy.terms(pose, idx)
            contacts = run.hands.forward(pose, idx).contacts  # [B, 2, K, 3]
            contact_sdf = run.energy.obj.signed_distance(contacts).numpy()
        passed = config.energy_filter.passes(terms)
        failed_condition = filter_failures(terms, config.energy_filter)
        grasps = run.hands.to_grasp(pose, run.first_hand, asset.id)
        verdict = validator.validate(grasps, skip=[None if ok else "energy_filter"
                                                   for ok in passed])  # fmt: skip
        palm = _palm_sdf(run, pose)
        pair_terms = {name: value.sum(-1).numpy() for name, value in terms.items()}
        weighted = {name: weights.get(name, 1.0) * v for name, v in pair_terms.items()}
        for b in range(len(grasps)):
            reason = verdict.reason[b]
            block = blocking_term(reason)
            if reason == "energy_filter":
                block = f"filter:{failed_condition[b]}"
            row = {
                "method": method_name, "object": asset.id, "category": asset.category,
                "steps": k, "candidate": b,
                "palm_sdf_m": _rounded(palm[b]),
                "contact_sdf_m": _rounded(contact_sdf[b]),
                "contact_abs_mean_m": round(float(np.abs(contact_sdf[b]).mean()), 5),
                "terms": {n: round(float(v[b]), 6) for n, v in pair_terms.items()},
                "energy": round(float(sum(v[b] for v in weighted.values())), 5),
                "dominant_term": max(weighted, key=lambda n: weighted[n][b]),
                "filter_passed": bool(passed[b]),
                "filter_failure": failed_condition[b],
                "valid": bool(verdict.success[b]),
                "reason": reason,
                "blocking": block,
                "start": {n: _rounded(v[b], 2 if n.endswith("deg") else 5)
                          for n, v in start.items()},
            }  # fmt: skip
            rows.append(row)
    return ObjectDiagnosis(method_name, asset.id, rows, poses, np.asarray(run.first_hand))


def _palm_sdf(run: PreparedRun, pose: torch.Tensor) -> np.ndarray:
    """[B, 2] signed distance of the palm centres in the optimiser's distance field."""
    centres = torch.as_tensor(palm_centres(run.hands, pose), dtype=torch.float32)
    with torch.no_grad():
        return run.energy.obj.signed_distance(centres).double().numpy()


def _quartiles(values: Iterable[float]) -> list[float] | None:
    a = np.asarray(list(values), dtype=float)
    if a.size == 0:
        return None
    return np.round(np.percentile(a, [25, 50, 75]), 4).tolist()


def summarize(rows: Sequence[dict]) -> list[dict]:
    """One entry per (method, steps) over all objects: counts, quartiles [25, 50, 75] of
    palm and contact distances (palm: every hand; contacts: per-candidate mean |sdf|),
    median terms, blocking-term counts and, for keypoint starts, the start angles and the
    success of starts that face the surface (both hands within FACING_DEG of the inward
    normal) against those that do not."""
    groups: dict[tuple[str, int], list[dict]] = {}
    for row in rows:
        groups.setdefault((row["method"], row["steps"]), []).append(row)
    out = []
    for (method, steps), group in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        palm = [d for r in group for d in r["palm_sdf_m"]]
        entry = {
            "method": method, "steps": steps, "n": len(group),
            "n_objects": len({r["object"] for r in group}),
            "n_valid": sum(r["valid"] for r in group),
            "n_filter_passed": sum(r["filter_passed"] for r in group),
            "palm_sdf_m": _quartiles(palm),
            "palm_inside_share": round(float(np.mean(np.asarray(palm) < 0)), 3),
            "contact_abs_mean_m": _quartiles(r["contact_abs_mean_m"] for r in group),
            "term_medians": {n: round(float(np.median([r["terms"][n] for r in group])), 5)
                             for n in group[0]["terms"]},
            "blocking": dict(sorted(Counter(r["blocking"] for r in group
                                            if r["blocking"]).items())),
            "dominant_term": dict(sorted(Counter(r["dominant_term"] for r in group).items())),
        }  # fmt: skip
        if "approach_vs_normal_deg" in group[0]["start"]:
            entry["start_approach_vs_normal_deg"] = _quartiles(
                a for r in group for a in r["start"]["approach_vs_normal_deg"])
            entry["start_ray_vs_normal_deg"] = _quartiles(
                a for r in group for a in r["start"]["ray_vs_normal_deg"])
            entry["start_keypoint_hull_depth_m"] = _quartiles(
                d for r in group for d in r["start"]["keypoint_hull_depth_m"])
            dense = [r for r in group if "keypoint_label_density" in r["start"]]
            if dense:
                # starts where both keypoints lie in regions most validated grasps touch,
                # against those where one does not
                common = [min(r["start"]["keypoint_label_density"]) >= DENSE_LABELS for r in dense]
                entry["start_keypoint_label_density"] = _quartiles(
                    d for r in dense for d in r["start"]["keypoint_label_density"])
                entry["dense_starts"] = {
                    "n": int(sum(common)),
                    "n_valid": int(sum(r["valid"] for r, c in zip(dense, common, strict=True)
                                       if c)),
                    "n_other": int(len(dense) - sum(common)),
                    "n_other_valid": int(sum(r["valid"] for r, c in
                                             zip(dense, common, strict=True) if not c)),
                }  # fmt: skip
            facing = [max(r["start"]["approach_vs_normal_deg"]) < FACING_DEG for r in group]
            entry["facing_starts"] = {
                "n": int(sum(facing)),
                "n_valid": int(sum(r["valid"] for r, f in zip(group, facing, strict=True) if f)),
                "n_other": int(len(group) - sum(facing)),
                "n_other_valid": int(sum(r["valid"] for r, f in zip(group, facing, strict=True)
                                         if not f)),
            }  # fmt: skip
        out.append(entry)
    return out
