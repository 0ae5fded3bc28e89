"""The grasp pipeline's stages in-process (:mod:`bidex.pipeline`), on one RobotSim world.

The same library calls the graph's nodes make -- :func:`bidex_perception.cloud.object_cloud`
(sim), ``AffordanceNet.predict_pairs`` (affordance), :func:`bidex_refine.refine.refine_cloud`
(refine), :class:`bidex_arm_ik.reachability.ReachabilityChecker` (ik_filter),
:func:`bidex_arm_ik.execution.run_plan` (executor) -- without DDS and with simulated rather
than wall time. ``bidex trials`` runs :func:`bidex.pipeline.run_pipeline` on these; the
executor node runs it on its ROS stages.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from bidex.pipeline import (
    Executed,
    GraspRequestSpec,
    Perceived,
    PipelineConfig,
    Ranked,
    Reachable,
    StageFailure,
    plan_executable,
)
from bidex_arm_ik.execution import ExecutionConfig, ExecutionPlan, SimRobot, palm_poses_of, run_plan
from bidex_common.arm import SIDES


class SimScene:
    """Perception of the object on an in-process ``RobotSim`` (its camera, depth noise and
    extrinsic error); the world is built per trial, so there is nothing to spawn."""

    def __init__(self, sim, seed: int) -> None:
        self.sim, self.seed = sim, seed

    async def spawn(self, object_id: str, extent: float) -> None:
        raise StageFailure("the in-process scene is built per trial: no spawn")

    async def perceive(self, spawned: bool) -> Perceived:
        from bidex_perception.cloud import object_cloud

        sim = self.sim
        try:
            rgb, depth = sim.render_rgbd()
            pts, nrm = object_cloud(rgb, depth, sim.camera_info(), sim.camera_extrinsic(),
                                    seed=self.seed, arm_q={s: sim.arm_q(s) for s in SIDES})
        except ValueError as exc:
            raise StageFailure(str(exc)) from exc
        return Perceived(pts, nrm)


@dataclass
class ModelAffordance:
    """Keypoint pairs from a loaded AffordanceNet (``model`` None: every call fails with
    ``error``), drawn as the executor asks the affordance node for them."""

    model: object | None
    error: str = ""
    selection: str = ""
    temperature: float = 0.0

    async def keypoints(self, cloud: Perceived, n_pairs: int, seed: int):
        if self.model is None:
            raise StageFailure(self.error or "no affordance model")
        import torch

        from bidex_affordance.inference import DEFAULT_SELECTION, DEFAULT_TEMPERATURE

        pred = self.model.predict_pairs(cloud.points, cloud.normals, n_pairs,
                                        self.selection or DEFAULT_SELECTION,
                                        self.temperature or DEFAULT_TEMPERATURE,
                                        torch.Generator().manual_seed(seed))  # fmt: skip
        return pred["first_points"], pred["second_points"]


class LocalRefiner:
    """:func:`bidex_refine.refine.refine_cloud` with the refine node's defaults; methods with
    the arms in generation check their starts with ``checker`` (the IK filter's)."""

    def __init__(self, checker=None) -> None:
        self.checker = checker

    async def refine(self, cloud: Perceived, first, second, spec: GraspRequestSpec) -> Ranked:
        from bidex.paths import ROOT
        from bidex_affordance.defaults import GRASP_PRIOR
        from bidex_arm_ik.reach_field import REACH_FIELD, ReachFieldError, load_field_cached
        from bidex_refine.grasp_prior import load_prior_cached
        from bidex_refine.methods import METHODS
        from bidex_refine.refine import RefineConfig, RefineError, refine_cloud

        try:
            prior = load_prior_cached(ROOT / GRASP_PRIOR)
        except ValueError:  # prior-start methods then fail with refine_cloud's reason
            prior = None
        reach_field = pair_check = None
        if METHODS.get(spec.method) is not None and METHODS[spec.method].reach is not None:
            from bidex_arm_ik.reachability import pairs_reachable

            def pair_check(pos, rot):
                return pairs_reachable(pos, rot, self.checker)

            try:
                reach_field = load_field_cached(ROOT / REACH_FIELD)
            except ReachFieldError as exc:
                raise StageFailure(f"method {spec.method!r} places the arms: {exc}") from exc
        try:
            res = refine_cloud(cloud.points, cloud.normals, first, second,
                               RefineConfig(method=spec.method, steps=spec.steps,
                                            n_candidates=spec.n_candidates, seed=spec.seed),
                               prior=prior, reach_field=reach_field, pair_check=pair_check)
        except RefineError as exc:
            raise StageFailure(str(exc)) from exc
        return Ranked(res.grasps, np.asarray(res.energy, dtype=float))


class LocalReachability:
    """The ik_filter node's check of every candidate, in rank order."""

    def __init__(self, checker) -> None:
        self.checker = checker

    async def filter(self, ranked: Ranked) -> Reachable:
        ranks, sols, reasons = [], [], Counter()
        for i in range(len(ranked.grasps)):
            palms = palm_poses_of(ranked.grasps, i)
            r = self.checker.check_bimanual(palms["right"], palms["left"])
            if r.reachable:
                ranks.append(i)
                sols.append(r.q)
            else:
                reasons[r.reason.split(" (")[0]] += 1
        if not ranks:
            top = "; ".join(f"{k} x{v}" for k, v in reasons.most_common(3))
            raise StageFailure(f"none of {len(ranked.grasps)} grasps reachable ({top})")
        return Reachable(ranked.grasps[ranks], sols, ranks)


class SimExecution:
    """:func:`bidex_arm_ik.execution.run_plan` on the in-process robot (arms start at home)."""

    def __init__(self, sim, config: ExecutionConfig) -> None:
        self.sim, self.config = sim, config

    def plan(self, reachable: Reachable, points: np.ndarray, config: PipelineConfig):
        return plan_executable(reachable, points, config, start_q=None)  # arms at home

    async def execute(self, reachable: Reachable, k: int, plan: ExecutionPlan) -> Executed:
        ex = run_plan(SimRobot(self.sim), plan, self.config)
        return Executed(ex.success, ex.reason, float(ex.lift_height_m), {}, ex.failed_phase)
