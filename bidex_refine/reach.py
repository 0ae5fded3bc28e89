"""The arms inside refinement: a reachability term and reachability-ranked starts.

Refining in the robot ``base`` frame (the graph, ``bidex trials``), a grasp is only useful if
both arms can take their hands through pre-grasp, grasp and lift. Two uses of the arms'
learned reachability field (:mod:`bidex_arm_ik.reach_field`) bring that into generation:

* :class:`ReachAwareEnergy` adds ``reach`` = -log p(reachable) per hand to the grasp energy,
  weighted by :attr:`ReachConfig.weight`; it is differentiable, one small MLP per hand in the
  optimiser's batch;
* :func:`reachable_pick` chooses each hand's grasp-prior record among its most similar ones:
  the least penetrating of those the arm can reach, so the start's approach direction is one
  the arm can take;
* :func:`rank_starts` orders candidate starts by the same term before refinement, so the
  keypoint pairs and hand assignments that the arms can serve from here are refined first.

Both are off for object-frame evaluation (Table I keeps its protocol: methods without a
``reach`` configuration). The exact IK filter stays the final check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bidex_refine.energy import GraspEnergy


@dataclass(frozen=True)
class ReachConfig:
    """How a method uses the arms' reachability field."""

    weight: float = 2.0  # energy weight of softplus(margin - logit), per hand
    # logit a pose must clear to count as reachable (record pick) and below which the term
    # still pushes: the field's held-out errors sit at its boundary
    margin: float = 3.0
    # keypoint pairs asked of the affordance model per candidate: the starts of every pair,
    # in both hand assignments, are ranked and the most reachable ones refined
    oversample: int = 4

    def __post_init__(self) -> None:
        if self.weight < 0:
            raise ValueError(f"ReachConfig.weight must be >= 0, got {self.weight}")
        if self.oversample < 1:
            raise ValueError(f"ReachConfig.oversample must be >= 1, got {self.oversample}")


class ReachAwareEnergy:
    """A :class:`GraspEnergy` with the ``reach`` term added (same interface for the optimiser:
    ``config``, ``hands``, ``terms``, ``weighted``, call)."""

    def __init__(self, base: GraspEnergy, field, weight: float, margin: float = 0.0) -> None:
        self.base, self.field, self.weight, self.margin = base, field, float(weight), margin
        self.obj, self.config, self.hands = base.obj, base.config, base.hands

    def terms(self, pose: torch.Tensor, contact_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        out = self.base.terms(pose, contact_idx)
        trans, rot, _ = self.hands.split(pose)
        out["reach"] = self.field.energy(trans, rot, self.margin)
        return out

    def weighted(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        rest = {k: v for k, v in terms.items() if k != "reach"}
        total = self.base.weighted(rest)
        if "reach" in terms:
            total = total + self.weight * terms["reach"]
        return total

    def __call__(self, pose: torch.Tensor, contact_idx: torch.Tensor) -> torch.Tensor:
        return self.weighted(self.terms(pose, contact_idx))


def start_reach_energy(field, pos: np.ndarray, rot: np.ndarray, margin: float = 0.0
                       ) -> np.ndarray:  # fmt: skip
    """Pair reach energy [B] of start poses (pos [B, 2, 3], rot [B, 2, 3, 3], base frame)."""
    with torch.no_grad():
        e = field.energy(torch.as_tensor(pos, dtype=torch.float32),
                         torch.as_tensor(rot, dtype=torch.float32), margin)  # fmt: skip
    return e.sum(-1).double().numpy()


def reachable_pick(field, margin: float):
    """A record pick for :func:`bidex_refine.initializations.keypoint_init`: per candidate and
    hand, of the k retrieved records (pos [B, 2, k, 3], rot [B, 2, k, 3, 3], penetration depth
    [B, 2, k]) the least penetrating one whose logit clears ``margin``; where none does, the
    one the arm reaches most easily."""

    def pick(pos: np.ndarray, rot: np.ndarray, joints: np.ndarray, depth: np.ndarray
             ) -> np.ndarray:  # fmt: skip
        with torch.no_grad():  # [B, 2, k] -> hands last, as the field takes them
            logit = field.logit(torch.as_tensor(np.swapaxes(pos, 1, 2), dtype=torch.float32),
                                torch.as_tensor(np.swapaxes(rot, 1, 2), dtype=torch.float32))
        logit = np.swapaxes(logit.double().numpy(), 1, 2)
        ok = logit > margin
        least_deep = np.where(ok, depth, np.inf).argmin(-1)
        return np.where(ok.any(-1), least_deep, logit.argmax(-1))

    return pick


#: added to the rank energy of a start the exact check did not pass (or did not look at)
UNCHECKED_PENALTY = 1e3


def checked_pairs(pair_check, pos: np.ndarray, rot: np.ndarray, energy: np.ndarray, n: int,
                  max_energy: float = 2.0) -> np.ndarray:  # fmt: skip
    """Which starts the exact check passes, bool [M]. Checked in order of the field's energy,
    ``n`` at a time, until ``n`` have passed or no start is left whose field energy is below
    ``max_energy`` (~ both hands just clear of the margin): the exact check costs IK per pose,
    the field almost nothing."""
    ok = np.zeros(len(energy), dtype=bool)
    order = np.argsort(energy, kind="stable")
    order = order[energy[order] < max_energy]
    for start in range(0, len(order), n):
        if ok.sum() >= n:
            break
        chunk = order[start:start + n]
        ok[chunk] = np.asarray(pair_check(pos[chunk], rot[chunk]), dtype=bool)
    return ok


def rank_starts(energy: np.ndarray, option: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` starts to refine: each option (a keypoint pair in one hand
    assignment) once before any is taken twice, and within that the lowest reach energy
    first. ``energy`` [M], ``option`` [M] (the option each start came from)."""
    energy, option = np.asarray(energy, dtype=float), np.asarray(option)
    if len(energy) != len(option):
        raise ValueError("energy and option must have one entry per start")
    if n > len(energy):
        raise ValueError(f"asked for {n} starts of {len(energy)}")
    by_option = np.argsort(option, kind="stable")  # the how-many-th start of its option
    first = np.r_[0, np.flatnonzero(np.diff(option[by_option])) + 1]
    repeat = np.empty(len(option), dtype=np.int64)
    repeat[by_option] = np.arange(len(option)) - np.repeat(first, np.diff(np.r_[first,
                                                                                len(option)]))
    order = np.lexsort((np.arange(len(energy)), np.nan_to_num(energy, nan=np.inf), repeat))
    return order[:n]
