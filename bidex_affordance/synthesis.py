"""Synthesize + validate: composes bidex_refine (optimiser) with bidex_sim_bridge (MuJoCo).

Lives here (not in bidex_refine) because the refine library must not import the simulator;
the affordance dataset generation is its main user.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from bidex_common.grasp import BimanualGrasp
from bidex_refine.energy import GraspEnergy
from bidex_refine.hand_pair import HandPair
from bidex_refine.initializations import initial_state, keypoint_init, random_init
from bidex_refine.methods import MethodConfig
from bidex_refine.object_model import ObjectModel
from bidex_refine.optimizer import optimize
from bidex_sim_bridge.validator import GraspValidator, ValidationConfig, ValidationResult


@dataclass(frozen=True)
class EnergyFilter:
    """Pre-validation filter on the final energy terms (sums over both hands).

    Loose on purpose: the MuJoCo validator is the judge; the filter only skips simulating
    candidates that are clearly not grasps (contacts centimetres off the surface, deep
    penetration). Thresholds in metres (sum over the 8 contacts / all probes)."""

    max_dis: float = 0.08
    max_pen: float = 0.02
    enabled: bool = True

    def passes(self, terms: dict[str, torch.Tensor]) -> np.ndarray:
        if not self.enabled:
            return np.ones(terms["dis"].shape[0], dtype=bool)
        dis = terms["dis"].sum(-1).numpy()
        pen = terms["pen"].sum(-1).numpy()
        return (dis <= self.max_dis) & (pen <= self.max_pen)


@dataclass
class SynthResult:
    object_id: str
    method: str
    steps: int
    grasps: BimanualGrasp
    terms: dict[str, np.ndarray]  # [B, 2] each
    energy: np.ndarray  # [B] pair energy
    passed_filter: np.ndarray  # [B]
    validation: ValidationResult
    optimize_s: float
    validate_s: float
    wall_s: float
    accept_rate: float
    extra: dict = field(default_factory=dict)

    @property
    def n_candidates(self) -> int:
        return len(self.grasps)

    def summary(self) -> dict:
        v = self.validation.summary()
        return {
            "object": self.object_id,
            "method": self.method,
            "steps": self.steps,
            "n_candidates": self.n_candidates,
            "n_filtered_out": int((~self.passed_filter).sum()),
            "n_success": v["n_success"],
            "success_rate": v["success_rate"],
            "failure_reasons": v["failure_reasons"],
            "optimize_s": round(self.optimize_s, 2),
            "validate_s": round(self.validate_s, 2),
            "wall_s": round(self.wall_s, 2),
            "valid_grasps_per_s": round(v["n_success"] / self.wall_s, 3) if self.wall_s else 0,
            "accept_rate": round(self.accept_rate, 3),
            "mean_terms": {k: round(float(a.sum(-1).mean()), 5) for k, a in self.terms.items()},
            "diversity_wrist_m": round(wrist_diversity(self.grasps, self.validation.success), 4),
        }

    def save(self, path: str | Path, config: dict) -> Path:
        extra = {f"term_{k}": v for k, v in self.terms.items()}
        extra.update({
            "energy": self.energy,
            "passed_filter": self.passed_filter,
            "success": self.validation.success,
            "translation_m": self.validation.translation_m,
            "rotation_deg": self.validation.rotation_deg,
            "max_penetration_mm": self.validation.max_penetration_mm,
            "hand_hand_penetration_mm": self.validation.hand_hand_penetration_mm,
            "self_penetration_mm": self.validation.self_penetration_mm,
            "reason": np.array(self.validation.reason, dtype="U64"),
        })  # fmt: skip
        meta = {"method": self.method, "steps": self.steps, "config": config,
                "summary": self.summary()}  # fmt: skip
        self.grasps.save(path, extra=extra, meta=json.loads(json.dumps(meta, default=str)))
        return Path(path)


def wrist_diversity(grasps: BimanualGrasp, mask: np.ndarray | None = None) -> float:
    """Mean pairwise distance (m) between the concatenated wrist positions of two grasps;
    over the successful ones when ``mask`` is given (0 with fewer than two)."""
    pos = grasps.wrist_pos.reshape(len(grasps), 6)
    if mask is not None:
        pos = pos[np.asarray(mask, dtype=bool)]
    if len(pos) < 2:
        return 0.0
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    return float(d[np.triu_indices(len(pos), 1)].mean())


def synthesize(asset, method: MethodConfig, steps: int, batch: int, seed: int = 0,
               keypoints: np.ndarray | None = None, first_hand: np.ndarray | None = None,
               validation: ValidationConfig = ValidationConfig(),
               energy_filter: EnergyFilter = EnergyFilter(), progress: bool = True,
               object_model: ObjectModel | None = None,
               validator: GraspValidator | None = None,
               init_poses: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
               prior=None) -> SynthResult:  # fmt: skip
    """Initialise ``batch`` pairs, optimise ``steps`` iterations, filter, validate. Keypoint
    methods with the grasp-ready start need ``prior`` (a GraspPrior)."""
    if batch <= 0:
        raise ValueError(f"--batch must be positive, got {batch}")
    if steps < 0:
        raise ValueError(f"--steps must be >= 0, got {steps}")
    t0 = time.perf_counter()
    obj = object_model or ObjectModel.from_asset(asset)
    hands = HandPair()
    if method.init == "random":
        pos, rot, q = random_init(asset, batch, seed, method.init_config)
    elif method.init == "keypoints":
        if keypoints is None:
            raise ValueError(
                f"method {method.name!r} starts from keypoints; pass keypoints [B, 2, 3] "
                "(right, left) or use a random-init method"
            )
        keypoints = np.asarray(keypoints, dtype=float)
        if keypoints.shape[0] != batch:
            raise ValueError(f"got {keypoints.shape[0]} keypoint pairs for batch {batch}")
        pos, rot, q = keypoint_init(asset, keypoints, seed, method.init_config, prior)
    elif method.init == "poses":
        if init_poses is None:
            raise ValueError(
                f"method {method.name!r} refines given poses; pass init_poses (wrist_pos "
                "[B,2,3], wrist_rot [B,2,3,3], joints [B,2,22]), e.g. from "
                "bidex_baselines.ddpm.sample_grasps"
            )
        pos, rot, q = (np.asarray(a, dtype=float) for a in init_poses)
        if not (len(pos) == len(rot) == len(q) == batch):
            raise ValueError(f"got {len(pos)} initial poses for batch {batch}")
    else:
        raise ValueError(f"unknown init {method.init!r}")
    nearest = method.init_config.contacts == "nearest"
    pose, idx = initial_state(hands, pos, rot, q, seed, obj.signed_distance if nearest else None)
    energy = GraspEnergy(obj, method.energy, hands)
    opt = optimize(energy, pose, idx, steps, method.annealing, seed=seed, progress=progress)
    grasps = hands.to_grasp(opt.pose, first_hand, asset.id)
    terms = {k: v.numpy() for k, v in opt.terms.items()}
    passed = energy_filter.passes(opt.terms)
    t1 = time.perf_counter()
    validator = validator or GraspValidator(asset, validation)
    result = validator.validate(grasps, skip=[None if ok else "energy_filter" for ok in passed])
    t2 = time.perf_counter()
    return SynthResult(asset.id, method.name, steps, grasps, terms,
                       opt.energy.sum(-1).numpy(), passed, result, t1 - t0, t2 - t1,
                       t2 - t0, opt.accept_rate)  # fmt: skip


def method_config_dict(method: MethodConfig) -> dict:
    return asdict(method)
