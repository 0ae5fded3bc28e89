"""The grasp request, ROS-free: what a request may ask for, checked as a whole before any work.

A grasp request names an object (a library id, or a mesh file with its extent), a method, an
optimiser budget (steps x candidates, 0 = the refine defaults), a seed and whether to execute.
:func:`check_request` validates every field against :class:`RequestLimits` in microseconds,
before spawn, perception, affordance or refine run, and the :class:`RequestError` it raises
names the field; every value it quotes is bounded (:func:`bidex_common.text.quote`). The
executor node and the in-process commands (``bidex trials``) both call it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Protocol

import numpy as np

from bidex_arm_ik.execution import ExecutionConfig, ExecutionPlan
from bidex_common.grasp import BimanualGrasp
from bidex_common.text import quote

#: largest value of a ROS int32 field (steps, n_candidates, seed)
INT32_MAX = 2**31 - 1


class RequestError(ValueError):
    """A grasp request refused before any work started (the message names the field)."""


@lru_cache(maxsize=1)
def _library_ids() -> frozenset[str]:
    from bidex_common.objects.library import all_ids

    return frozenset(all_ids())


@lru_cache(maxsize=1)
def _mesh_suffixes() -> tuple[str, ...]:
    from bidex_common.objects.user import MESH_SUFFIXES

    return tuple(MESH_SUFFIXES)


def served_methods() -> tuple[str, ...]:
    """Methods a grasp request may name: those that start from random poses or from the
    affordance model's keypoints (not the label oracle, not the pose-sampling ddpm)."""
    from bidex_refine.methods import METHODS

    return tuple(m for m, c in METHODS.items() if c.init == "random"
                 or c.keypoint_source in ("model", "joint-model"))  # fmt: skip


@dataclass(frozen=True)
class RequestLimits:
    """Bounds of a grasp request's fields (the refine node's max_steps / max_candidates)."""

    max_steps: int = 20000
    max_candidates: int = 256
    max_object_id_chars: int = 256
    min_extent_m: float = 0.05
    max_extent_m: float = 2.0

    def __post_init__(self) -> None:
        for name in ("max_steps", "max_candidates", "max_object_id_chars"):
            if not 1 <= getattr(self, name) <= INT32_MAX:
                raise ValueError(f"RequestLimits.{name} must be in [1, {INT32_MAX}], got "
                                 f"{getattr(self, name)}")  # fmt: skip
        if not 0 < self.min_extent_m <= self.max_extent_m:
            raise ValueError("RequestLimits: need 0 < min_extent_m <= max_extent_m")


@dataclass(frozen=True)
class GraspRequestSpec:
    """One grasp request (the fields of ``bidex_interfaces/GraspRequest``)."""

    object_id: str = ""  # "" = whatever is on the table
    object_extent: float = 0.0  # meshes: largest extent [m]; 0 = the sim's object_extent
    method: str = ""  # "" = the default method
    steps: int = 0  # 0 = the refine default
    n_candidates: int = 0
    seed: int = 0
    execute: bool = True

    @property
    def is_mesh(self) -> bool:
        return self.object_id.lower().endswith(_mesh_suffixes())


def check_object_id(object_id: str, limits: RequestLimits = RequestLimits()) -> str:
    """``object_id`` stripped, if it is empty, a library id or a mesh file name; else
    RequestError naming the field. Whether a mesh path may be opened is the sim's decision
    (its allow-listed directories); here only its form is checked."""
    oid = str(object_id).strip()
    if len(oid) > limits.max_object_id_chars:
        raise RequestError(f"object_id is {len(oid)} characters long (at most "
                           f"{limits.max_object_id_chars}): {quote(oid)}")  # fmt: skip
    if any(ord(c) < 32 or ord(c) == 127 for c in oid):
        raise RequestError(f"object_id holds control characters: {quote(oid)}")
    if not oid or oid in _library_ids() or oid.lower().endswith(_mesh_suffixes()):
        return oid
    raise RequestError(f"object_id {quote(oid)} is neither a library id (e.g. 'pot/003'; "
                       "`bidex objects list`) nor a mesh file ("
                       f"{', '.join(_mesh_suffixes())})")  # fmt: skip


def _int_field(name: str, value: object, lo: int, hi: int, note: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise RequestError(f"{name} must be an integer, got {quote(value)}")
    if not lo <= value <= hi:
        raise RequestError(f"{name} = {value} is out of range [{lo}, {hi}]{note}")
    return int(value)


def check_request(spec: GraspRequestSpec, limits: RequestLimits = RequestLimits(),
                  default_method: str = "ours",
                  methods: tuple[str, ...] | None = None) -> GraspRequestSpec:  # fmt: skip
    """The request with its defaults filled in (method) and the object id stripped, when every
    field is valid; else RequestError naming the first bad field."""
    oid = check_object_id(spec.object_id, limits)
    try:
        extent = float(spec.object_extent)
    except (TypeError, ValueError):
        raise RequestError(f"object_extent must be a number, got {quote(spec.object_extent)}"
                           ) from None  # fmt: skip
    if not math.isfinite(extent) or (extent != 0.0 and not
                                     limits.min_extent_m <= extent <= limits.max_extent_m):
        raise RequestError(f"object_extent = {extent:g} m is out of range (0 = the sim's "
                           f"default, else {limits.min_extent_m:g}-{limits.max_extent_m:g} m)")
    served = served_methods() if methods is None else methods
    method = str(spec.method).strip() or default_method
    if method not in served:
        raise RequestError(f"method {quote(method)} is unknown or not served; the graph serves "
                           f"{', '.join(served)}")  # fmt: skip
    steps = _int_field("steps", spec.steps, 0, limits.max_steps, " (0 = the refine default)")
    n = _int_field("n_candidates", spec.n_candidates, 0, limits.max_candidates,
                   " (0 = the refine default)")  # fmt: skip
    seed = _int_field("seed", spec.seed, 0, INT32_MAX, "")
    return replace(spec, object_id=oid, object_extent=extent, method=method, steps=steps,
                   n_candidates=n, seed=seed)  # fmt: skip


# ----------------------------------------------------------------------------- the pipeline
#
# spawn -> perception -> [affordance] -> refine -> reachability -> plan -> execute, with the
# stages as protocols: the executor node implements them over ROS services and the execution
# action (bidex_arm_ik/executor_node.py), ``bidex trials`` in-process on a RobotSim
# (bidex/local_stages.py). The stage methods are coroutines: the ROS ones await rclpy futures
# inside the node's executor; the in-process ones never suspend, so :func:`run_sync` drives the
# same coroutine to its end in one step.


class StageFailure(RuntimeError):
    """A stage that failed; the message says why (the pipeline prefixes the stage name)."""


@dataclass
class Perceived:
    """The object cloud (base frame) and, for adapters, the message or frame it came from."""

    points: np.ndarray  # (N, 3)
    normals: np.ndarray | None  # (N, 3)
    source: object = None


@dataclass
class Ranked:
    """Refined grasps, best (lowest energy) first, base frame."""

    grasps: BimanualGrasp
    energy: np.ndarray  # (B,)
    source: object = None  # e.g. the refine node's messages


@dataclass
class Reachable:
    """The reachable grasps in rank order with their arm solutions (side -> phase -> q)."""

    grasps: BimanualGrasp
    solutions: list
    ranks: list[int] | None = None  # index of each in Ranked (None: not known)
    source: object = None


@dataclass
class Executed:
    success: bool
    reason: str
    lift_height_m: float
    phase_s: dict[str, float]
    failed_phase: str | None = None


class Scene(Protocol):
    async def spawn(self, object_id: str, extent: float) -> None:
        """Put ``object_id`` on the table (StageFailure if it cannot)."""

    async def perceive(self, spawned: bool) -> Perceived:
        """The object cloud (after the spawn, if ``spawned``)."""


class Affordance(Protocol):
    async def keypoints(self, cloud: Perceived, n_pairs: int, seed: int
                        ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """(first, second) keypoints, (K, 3) each, base frame."""


class Refiner(Protocol):
    async def refine(self, cloud: Perceived, first: np.ndarray, second: np.ndarray,
                     spec: GraspRequestSpec) -> Ranked: ...  # fmt: skip


class ReachabilityFilter(Protocol):
    async def filter(self, ranked: Ranked) -> Reachable:
        """StageFailure when none is reachable (the reason summarises why)."""


class Execution(Protocol):
    def plan(self, reachable: Reachable, points: np.ndarray, config: PipelineConfig
             ) -> tuple[int, ExecutionPlan, list[str]]:  # fmt: skip
        """:func:`plan_executable` from where the arms are now."""

    async def execute(self, reachable: Reachable, k: int, plan: ExecutionPlan) -> Executed:
        """Run grasp ``k`` (StageFailure when it could not be run or did not end in time)."""


@dataclass
class Stages:
    scene: Scene
    affordance: Affordance | None  # None: keypoint methods fail at the affordance stage
    refiner: Refiner
    reachability: ReachabilityFilter
    execution: Execution


@dataclass(frozen=True)
class PipelineConfig:
    """The pipeline's own settings (each stage has its own)."""

    affordance_pairs: int = 16  # keypoint pairs when the request's n_candidates is 0
    affordance_max_pairs: int = 64  # never more (refine cycles them over the candidates)
    plan_timeout_s: float = 30.0
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)


@dataclass
class PipelineResult:
    success: bool
    stage: str  # "" on success, else the stage that failed
    reason: str  # "" on success, else "<stage>: why"
    timings: list[tuple[str, float]] = field(default_factory=list)
    grasp: BimanualGrasp | None = None  # the chosen (executed) grasp, one row
    grasp_rank: int | None = None  # its index among the refined grasps
    energy: float | None = None
    n_reachable: int = 0
    lift_height_m: float = 0.0
    source: object = None  # the chosen grasp's adapter object (e.g. its message)
    first_keypoints: np.ndarray | None = None  # the affordance keypoints, when predicted
    second_keypoints: np.ndarray | None = None
    candidates: BimanualGrasp | None = None  # every refined grasp, ranked
    cancelled: bool = False  # it ended because the requester cancelled it

    def timing_dict(self) -> dict[str, float]:
        return dict(self.timings)


def keypoint_oversample(method: str) -> int:
    """Keypoint pairs per candidate that ``method`` ranks before refining (1: none): by the
    arms' reachability (``ReachConfig.oversample``), else by how much the starts collide
    (``InitConfig.start_pool``)."""
    from bidex_refine.methods import METHODS

    if method not in METHODS:
        return 1
    reach = METHODS[method].reach
    return reach.oversample if reach is not None else METHODS[method].init_config.start_pool


def keypoint_method(method: str) -> bool:
    from bidex_refine.methods import METHODS

    return method in METHODS and METHODS[method].init == "keypoints"


def plan_executable(reachable: Reachable, points: np.ndarray, config: PipelineConfig,
                    start_q: dict | None) -> tuple[int, ExecutionPlan, list[str]]:  # fmt: skip
    """The first reachable grasp whose plan keeps the arms off the object's cloud and the
    fingers off the table on the way to the grasp (the IK filter checks arm-arm, arm-table and
    palm-table clearance only): (index, plan, reasons before it)."""
    from bidex_arm_ik.execution import PlanError, select_executable

    if len(reachable.solutions) != len(reachable.grasps):
        raise StageFailure(f"{len(reachable.grasps)} reachable grasps but "
                           f"{len(reachable.solutions)} arm solutions")  # fmt: skip
    limit = float(config.plan_timeout_s)
    stop_at = time.monotonic() + limit
    try:
        k, plan, reasons = select_executable(reachable.grasps, reachable.solutions, points,
                                             config.execution, start_q=start_q,
                                             should_stop=lambda: time.monotonic() > stop_at)
    except PlanError as exc:
        raise StageFailure(str(exc)) from exc
    if k is None and reasons and reasons[-1].startswith("stopped"):
        raise StageFailure(f"no executable grasp found within {limit:.0f} s ({reasons[-1]})")
    if k is None:
        raise StageFailure(f"none of {len(reachable.grasps)} reachable grasps has a clear way "
                           f"to the grasp; {reasons[0] if reasons else 'no reason given'}")
    return k, plan, reasons


async def run_pipeline(spec: GraspRequestSpec, stages: Stages,
                       config: PipelineConfig = PipelineConfig(),
                       log: Callable[[str], None] | None = None,
                       on_stage: Callable[[str, list[tuple[str, float]]], None] | None = None,
                       cancelled: Callable[[], bool] | None = None) -> PipelineResult:  # fmt: skip
    """One grasp request, already checked (:func:`check_request`), through every stage; the
    first failure ends it with ``"<stage>: why"``. ``on_stage(name, finished)`` is called as
    each stage starts (``finished``: the (stage, seconds) done so far); once ``cancelled()``
    is true no further stage starts (the result says ``"<stage>: cancelled ..."``; a stage
    that watches the same flag stops inside itself)."""
    out = PipelineResult(False, "", "")
    timings = out.timings

    async def timed(name: str, make):
        if cancelled is not None and cancelled():
            out.stage, out.reason, out.cancelled = name, f"{name}: cancelled before it began", True
            raise StageFailure(out.reason)
        if on_stage is not None:
            on_stage(name, list(timings))
        t0 = time.perf_counter()
        try:
            value = await make()
        except StageFailure as exc:
            out.stage, out.reason = name, f"{name}: {exc}"
            out.cancelled = cancelled is not None and cancelled()
            raise
        timings.append((name, time.perf_counter() - t0))
        return value

    try:
        spawned = bool(spec.object_id)
        if spawned:
            await timed("spawn", lambda: stages.scene.spawn(spec.object_id, spec.object_extent))
        cloud = await timed("perception", lambda: stages.scene.perceive(spawned))
        first = second = np.zeros((0, 3))
        if keypoint_method(spec.method):
            if stages.affordance is None:
                out.stage, out.reason = "affordance", "affordance: no affordance model"
                return out
            n_pairs = (min(spec.n_candidates, config.affordance_max_pairs)
                       if spec.n_candidates > 0 else config.affordance_pairs)  # fmt: skip
            # methods with a start pool or the arms in generation rank more pairs than they
            # refine
            n_pairs = min(n_pairs * keypoint_oversample(spec.method),
                          config.affordance_max_pairs)  # fmt: skip
            first, second = await timed("affordance", lambda: stages.affordance.keypoints(
                cloud, n_pairs, spec.seed))
            out.first_keypoints, out.second_keypoints = first, second
        ranked = await timed("refine", lambda: stages.refiner.refine(cloud, first, second, spec))
        out.candidates = ranked.grasps
        if len(ranked.grasps) == 0:
            out.stage, out.reason = "refine", "refine: answered success with no grasps"
            return out
        reachable = await timed("ik", lambda: stages.reachability.filter(ranked))
        out.n_reachable = len(reachable.grasps)

        async def plan_step():
            return stages.execution.plan(reachable, cloud.points, config)

        k, plan, reasons = await timed("plan", plan_step)
        if reasons and log is not None:
            log(f"took reachable grasp {k}; before it: " + "; ".join(reasons[:3]))
        out.grasp = reachable.grasps[[k]]
        out.grasp_rank = reachable.ranks[k] if reachable.ranks is not None else None
        if out.grasp_rank is not None:
            out.energy = float(ranked.energy[out.grasp_rank])
        out.source = (reachable.source[k] if isinstance(reachable.source, list)
                      else None)  # fmt: skip
        if not spec.execute:
            out.success = True
            return out
        if cancelled is not None and cancelled():
            out.stage, out.reason, out.cancelled = ("execute", "execute: cancelled before it "
                                                    "began", True)  # fmt: skip
            return out
        if on_stage is not None:
            on_stage("execute", list(timings))
        t0 = time.perf_counter()
        try:
            ex = await stages.execution.execute(reachable, k, plan)
        except StageFailure as exc:
            out.stage, out.reason = "execute", f"execute: {exc}"
            out.cancelled = cancelled is not None and cancelled()
            return out
        timings.extend(ex.phase_s.items())
        timings.append(("execute", time.perf_counter() - t0))
        out.lift_height_m = float(ex.lift_height_m)
        if not ex.success:
            out.stage = f"execute:{ex.failed_phase}" if ex.failed_phase else "execute"
            out.reason = f"execute: {ex.reason}"
            out.cancelled = cancelled is not None and cancelled()
            return out
        out.success = True
        return out
    except StageFailure:
        return out


def run_sync(coroutine):
    """The value of a pipeline coroutine whose stages never suspend (in-process stages)."""
    try:
        coroutine.send(None)
    except StopIteration as done:
        return done.value
    coroutine.close()
    raise RuntimeError("a stage suspended: in-process stages must not await anything that waits")
