"""Refine a sensed object cloud into ranked bimanual grasps (library code, no ROS).

This is what the ``refine`` node serves and what an in-process trial runner calls directly:

>>> res = refine_cloud(points, normals, first_kp, second_kp,              # doctest: +SKIP
...                    RefineConfig(method="ours", steps=1000, n_candidates=16))
>>> res.grasps.frame, res.energy[:3]                                    # doctest: +SKIP
('base', array([...]))                                  # best first, BimanualGrasp batch

Frames: the object model is built from the cloud in the cloud's own frame (the robot
``base``), so the optimiser works in that frame directly and the grasps come back in it; no
object frame is guessed from a partial view. The table top z = ``table_height`` in that frame
enters the energy as the table penetration term (``EnergyConfig.w_table``) and closes the
cloud's unseen underside (``CloudGeometry.support_z``: the hull reaches down to the table).

Keypoints and hands: the affordance model predicts a *first* and a *second* keypoint, not
which physical hand takes which. ``hand_assignment`` decides per pair: ``nearest_arm``
(default) gives each keypoint to the arm whose base is nearer (the assignment with the smaller
summed base-keypoint distance; needs the base frame), ``first_right`` / ``first_left`` fix it.
``first_hand`` of each grasp records the choice. Fewer keypoint pairs than ``n_candidates``
are cycled (the initialisation's random twist and joints still differ per candidate).

Ranking: by the optimiser's pair energy, lowest first; ``score`` = 1 / (1 + energy), in (0, 1],
higher is better (every energy term is >= 0). Candidates with a non-finite energy are dropped.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from bidex_common.arm import DEFAULT_LAYOUT, DualArmLayout
from bidex_common.grasp import FRAMES, BimanualGrasp
from bidex_common.hand import SIDES
from bidex_refine.energy import GraspEnergy
from bidex_refine.hand_pair import HandPair
from bidex_refine.initializations import (
    initial_state,
    keypoint_init,
    least_colliding,
    random_init,
    start_collision,
)
from bidex_refine.methods import METHODS, get_method
from bidex_refine.object_model import CloudGeometry, ObjectModel
from bidex_refine.optimizer import optimize
from bidex_refine.reach import (
    UNCHECKED_PENALTY,
    ReachAwareEnergy,
    checked_pairs,
    rank_starts,
    reachable_pick,
    start_reach_energy,
)

HAND_ASSIGNMENTS = ("nearest_arm", "first_right", "first_left", "by_y")
# Torch intra-op threads of the optimiser. One: torch's workers meet at a barrier after every
# op, and a step is hundreds of small ops, so when another job holds one of the cores a
# two-thread step waits on the descheduled worker each time. Measured at B = 256 on the
# shared 2-core machine (scripts/bench_step_ab.py, load average 8-12): 2406-3467 ms per step
# with two threads against 303-366 ms with one (7.9-9.5x). Two threads can only pay off on
# cores that nothing else uses; pass torch_threads=2 there.
DEFAULT_TORCH_THREADS = 1


class RefineError(ValueError):
    """A refine request that cannot be served (the message says why)."""


@dataclass(frozen=True)
class RefineConfig:
    """One refine request's settings (the node's parameters fill the defaults)."""

    method: str = "ours"  # bidex_refine.methods: keypoint methods or random-init baselines
    steps: int = 1000
    n_candidates: int = 16
    seed: int = 0
    table_height: float | None = 0.0  # table top z in the cloud's frame; None = no table
    w_table: float = 125.0  # the table is an obstacle like the object: w_pen's weight
    grid_resolution: int = 128  # SDF grid samples along the longest side
    grid_pad: float = 0.05  # m around the cloud
    surfel_radius: float | None = None  # None: the cloud's median point spacing
    normal_radius: float = 0.02  # m, for clouds without normals
    hand_assignment: str = "nearest_arm"
    max_keypoint_distance: float = 0.05  # m, a keypoint farther from the cloud is rejected
    max_grasps: int = 0  # return at most this many (0 = every candidate)
    # torch threads while optimising (restored after; 0 = leave the process's setting)
    torch_threads: int = DEFAULT_TORCH_THREADS

    def __post_init__(self) -> None:
        if self.hand_assignment not in HAND_ASSIGNMENTS:
            raise RefineError(f"hand_assignment must be one of {HAND_ASSIGNMENTS}, "
                              f"got {self.hand_assignment!r}")  # fmt: skip
        if self.steps < 0:
            raise RefineError(f"steps must be >= 0, got {self.steps}")
        if self.n_candidates < 1:
            raise RefineError(f"n_candidates must be >= 1, got {self.n_candidates}")
        if self.max_grasps < 0:
            raise RefineError(f"max_grasps must be >= 0, got {self.max_grasps}")
        if self.torch_threads < 0:
            raise RefineError(f"torch_threads must be >= 0, got {self.torch_threads}")


@dataclass
class RefineResult:
    """Ranked grasps (best first) with their energies, in the cloud's frame."""

    grasps: BimanualGrasp  # [B], frame = the cloud's frame
    energy: np.ndarray  # [B] pair energy (lower is better)
    score: np.ndarray  # [B] 1 / (1 + energy)
    terms: dict[str, np.ndarray]  # unweighted terms, [B, 2] each
    method: str
    steps: int
    n_candidates: int  # optimised (before dropping non-finite ones and max_grasps)
    accept_rate: float
    timings: dict[str, float] = field(default_factory=dict)  # grid_s, optimize_s, total_s

    def __len__(self) -> int:
        return len(self.grasps)


def _keypoint_array(name: str, a) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError) as exc:
        raise RefineError(f"{name} must be (K, 3) points: {exc}") from exc
    if not np.isfinite(arr).all():
        raise RefineError(f"{name} hold NaN or inf")
    return arr


def assign_hands(
    first: np.ndarray, second: np.ndarray, mode: str = "nearest_arm",
    layout: DualArmLayout = DEFAULT_LAYOUT,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """First/second keypoints [K, 3] -> (keypoints [K, 2, 3] in hand order (right, left),
    first_hand [K]: 0 when the right hand takes the first keypoint, 1 when the left does).

    The one hand-assignment policy of the project. ``nearest_arm`` (robot base frame): the
    pairing with the shorter total distance from each keypoint to its arm's base.
    ``by_y`` (object frame, the offline evaluation): the keypoint at larger y goes to the
    left hand. ``first_right`` / ``first_left``: fixed."""
    if mode == "by_y":
        first_hand = (first[:, 1] > second[:, 1]).astype(np.int64)
    elif mode == "first_right":
        first_hand = np.zeros(len(first), dtype=np.int64)
    elif mode == "first_left":
        first_hand = np.ones(len(first), dtype=np.int64)
    elif mode == "nearest_arm":
        base = {s: layout.base_pose(s)[0] for s in SIDES}
        keep = (np.linalg.norm(first - base["right"], axis=1)
                + np.linalg.norm(second - base["left"], axis=1))  # fmt: skip
        swap = (np.linalg.norm(first - base["left"], axis=1)
                + np.linalg.norm(second - base["right"], axis=1))  # fmt: skip
        first_hand = (swap < keep).astype(np.int64)
    else:
        raise RefineError(f"hand_assignment must be one of {HAND_ASSIGNMENTS}, got {mode!r}")
    right = np.where(first_hand[:, None] == 0, first, second)
    left = np.where(first_hand[:, None] == 0, second, first)
    return np.stack([right, left], axis=1), first_hand


def refine_cloud(points, normals, first_keypoints=(), second_keypoints=(),
                 config: RefineConfig = RefineConfig(), frame: str = "base",
                 object_id: str = "cloud", object_model: ObjectModel | None = None,
                 geometry: CloudGeometry | None = None,
                 layout: DualArmLayout = DEFAULT_LAYOUT,
                 should_stop: Callable[[], bool] | None = None,
                 prior=None, reach_field=None, pair_check=None) -> RefineResult:  # fmt: skip
    """Optimise ``config.n_candidates`` hand pairs on the cloud; ranked grasps in ``frame``.

    ``points`` (N, 3) and ``normals`` (N, 3) or None (estimated) are the object's cloud in
    ``frame``; keypoint methods need ``first_keypoints`` / ``second_keypoints`` (K, 3) in the
    same frame, random-init methods ignore them. ``object_model`` / ``geometry`` reuse an
    already built grid / cloud geometry (e.g. several requests on one cloud). Raises
    :class:`RefineError` (a ValueError) for input that cannot be refined, and
    :class:`~bidex_refine.optimizer.OptimizationStopped` when ``should_stop`` (asked before
    every optimiser step) says to stop. Methods with the grasp-ready start (``ours``) need
    ``prior``, a :class:`bidex_refine.grasp_prior.GraspPrior`; methods with the arms in
    generation (``ours-reach``) need ``reach_field``, a
    :class:`bidex_arm_ik.reach_field.ReachField`, and a cloud in the base frame: every keypoint
    pair is tried in both hand assignments (``hand_assignment`` does not apply), the starts are
    ranked by the field (:func:`bidex_refine.reach.rank_starts`) and the field's term joins
    the energy. ``pair_check`` (pos [M, 2, 3], rot [M, 2, 3, 3] -> bool [M], e.g.
    :func:`bidex_arm_ik.reachability.pairs_reachable`) is the exact filter on both arms at
    once: the starts it passes are refined first (the field knows one arm at a time, not the
    arms' clearance from each other)."""
    t0 = time.perf_counter()
    try:
        method = get_method(config.method)
    except KeyError as exc:
        raise RefineError(f"unknown method {config.method!r}; known: "
                          f"{', '.join(sorted(METHODS))}") from exc  # fmt: skip
    if method.init == "poses":
        raise RefineError(f"method {method.name!r} refines samples of a learned grasp prior, "
                          "which the cloud refiner does not serve; use a keypoint method "
                          "(e.g. 'ours') or a random-init one (e.g. 'bimangrasp')")  # fmt: skip
    if frame not in FRAMES:
        raise RefineError(f"frame must be one of {FRAMES}, got {frame!r}")
    if method.init == "keypoints" and method.init_config.start == "prior" and prior is None:
        raise RefineError(f"method {method.name!r} starts from the grasp prior, and none is "
                          "loaded (bidex train --model prior writes models/grasp_prior.npz)")
    if method.reach is not None:
        if frame != "base":
            raise RefineError(f"method {method.name!r} places the arms, which needs a cloud in "
                              f"the robot base frame, got {frame!r}")  # fmt: skip
        if reach_field is None:
            raise RefineError(f"method {method.name!r} needs the arms' reachability field, and "
                              "none is loaded (bidex train --model reach writes "
                              "models/reach_field.pt)")  # fmt: skip
    if config.hand_assignment == "nearest_arm" and frame != "base":
        raise RefineError(f"hand_assignment 'nearest_arm' needs clouds in the base frame, got "
                          f"{frame!r}")  # fmt: skip
    try:
        geo = geometry or CloudGeometry.build(points, normals, object_id=object_id,
                                              surfel_radius=config.surfel_radius,
                                              normal_radius=config.normal_radius,
                                              support_z=config.table_height)  # fmt: skip
    except ValueError as exc:
        raise RefineError(f"bad cloud: {exc}") from exc
    n = config.n_candidates
    first_hand = np.zeros(n, dtype=np.int64)
    if method.init == "keypoints":
        first = _keypoint_array("first keypoints", first_keypoints)
        second = _keypoint_array("second keypoints", second_keypoints)
        if len(first) == 0 or len(first) != len(second):
            raise RefineError(f"method {method.name!r} needs matching first and second "
                              f"keypoints, got {len(first)} and {len(second)}")  # fmt: skip
        for name, kp in (("first", first), ("second", second)):
            gap, _ = geo.nearest(kp)
            if (gap > config.max_keypoint_distance).any():
                k = int(np.argmax(gap))
                raise RefineError(f"{name} keypoint {k} is {gap[k]:.3f} m from the cloud "
                                  f"(> {config.max_keypoint_distance} m): not on this "
                                  "object")  # fmt: skip
        if method.reach is not None:  # every pair in both assignments; ranked after the init
            both = [assign_hands(first, second, mode, layout)
                    for mode in ("first_right", "first_left")]  # fmt: skip
            pairs = np.concatenate([b[0] for b in both])
            pair_first = np.concatenate([b[1] for b in both])
            take = np.arange(max(n, len(pairs))) % len(pairs)
        else:
            pairs, pair_first = assign_hands(first, second, config.hand_assignment, layout)
            # a start pool: every pair is started, the least colliding n are refined
            pool = method.init_config.start_pool > 1
            take = np.arange(max(n, len(pairs)) if pool else n) % len(pairs)
        keypoints, first_hand = pairs[take], pair_first[take]
    t_grid = time.perf_counter()
    obj = object_model or ObjectModel.from_geometry(geo, config.grid_resolution, config.grid_pad)
    grid_s = time.perf_counter() - t_grid
    try:
        if method.init == "keypoints":
            pick = (None if method.reach is None
                    else reachable_pick(reach_field, method.reach.margin))  # fmt: skip
            pos, rot, q = keypoint_init(geo, keypoints, config.seed, method.init_config, prior,
                                        pick=pick)  # fmt: skip
        else:
            pos, rot, q = random_init(geo, n, config.seed, method.init_config)
    except ValueError as exc:
        raise RefineError(f"cannot initialise the hands: {exc}") from exc
    if method.reach is not None and len(pos) > n:
        energy = start_reach_energy(reach_field, pos, rot, method.reach.margin)
        if pair_check is not None:
            energy = energy + np.where(checked_pairs(pair_check, pos, rot, energy, n), 0.0,
                                       UNCHECKED_PENALTY)  # fmt: skip
        keep = rank_starts(energy, take, n)
        pos, rot, q, first_hand = pos[keep], rot[keep], q[keep], first_hand[keep]
    energy_config = method.energy
    if config.table_height is not None and config.w_table > 0:
        energy_config = replace(energy_config, w_table=float(config.w_table),
                                table_height=float(config.table_height))  # fmt: skip
    hands = HandPair()
    nearest = method.init_config.contacts == "nearest"
    pose, idx = initial_state(hands, pos, rot, q, config.seed,
                              obj.signed_distance if nearest else None)  # fmt: skip
    if method.reach is None and len(pose) > n:  # the start pool (InitConfig.start_pool)
        keep = least_colliding(start_collision(GraspEnergy(obj, energy_config, hands), pose,
                                               idx), n)  # fmt: skip
        pose, idx, first_hand = pose[keep], idx[keep], first_hand[keep]
    t_opt = time.perf_counter()
    threads_before = torch.get_num_threads()
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    try:
        energy_fn = GraspEnergy(obj, energy_config, hands)
        if method.reach is not None and method.reach.weight > 0:
            energy_fn = ReachAwareEnergy(energy_fn, reach_field, method.reach.weight,
                                         method.reach.margin)  # fmt: skip
        opt = optimize(energy_fn, pose, idx, config.steps, method.annealing, seed=config.seed,
                       should_stop=should_stop)  # fmt: skip
    finally:
        torch.set_num_threads(threads_before)
    optimize_s = time.perf_counter() - t_opt
    energy = opt.energy.sum(-1).numpy().astype(np.float64)
    order = np.argsort(np.where(np.isfinite(energy), energy, np.inf), kind="stable")
    order = order[np.isfinite(energy[order])]
    if config.max_grasps:
        order = order[: config.max_grasps]
    if len(order) == 0:
        raise RefineError(f"every one of {n} candidates ended with a non-finite energy")
    grasps = replace(hands.to_grasp(opt.pose, first_hand, geo.id), frame=frame)[order]
    with torch.no_grad():
        terms = {k: v.numpy()[order] for k, v in opt.terms.items()}
    return RefineResult(grasps, energy[order], 1.0 / (1.0 + energy[order]), terms, method.name,
                        config.steps, n, opt.accept_rate,
                        {"grid_s": grid_s, "optimize_s": optimize_s,
                         "total_s": time.perf_counter() - t0})  # fmt: skip
