"""Grasp synthesis methods as configurations of one machinery (init + energy + annealer)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace

from bidex_refine.energy import EnergyConfig
from bidex_refine.initializations import InitConfig
from bidex_refine.optimizer import AnnealingConfig
from bidex_refine.reach import ReachConfig

INITS = ("random", "keypoints", "poses")


@dataclass(frozen=True)
class MethodConfig:
    name: str
    init: str  # "random" (inflated hull), "keypoints" (affordance/labels), "poses" (a prior)
    keypoint_source: str = ""  # for keypoint inits: "model", "joint-model", "labels"
    default_steps: int = 10_000
    energy: EnergyConfig = field(default_factory=EnergyConfig)
    annealing: AnnealingConfig = field(default_factory=AnnealingConfig)
    init_config: InitConfig = field(default_factory=InitConfig)
    description: str = ""
    # the arms in generation (bidex_refine.reach): None = object-frame refinement, no arms
    reach: ReachConfig | None = None


_INDEPENDENT = EnergyConfig(coupling="independent")
# The *-normal ablations start facing the surface at the keypoint (InitConfig.normal_weight
# 1) instead of along the paper's ray to the centre of mass. Measured (10 candidates, 1K
# steps, objects */000 seen, */010 unseen, */001 seen): with label keypoints it helps (oracle
# 31/210 -> 54/210 valid), with predicted ones it does not (ours 78/330 -> 76/330), so ours
# keeps the paper's start.
_SURFACE_NORMAL = InitConfig(normal_weight=1.0)
# The grasp-ready start: each hand placed as a validated grasp of a seen object held the most
# similar surface patch (bidex_refine.grasp_prior), its active contacts on the links nearest
# the surface. The paper's ray start stays as the *-ray rows. Of the 8 most similar records a
# hand takes the one that penetrates the object least (prior_rerank). Chosen on seen objects
# only (scripts/tune_prior_start.py, results/tune_prior_rerank.json: six seen objects, 72
# candidates, valid at 10/100/1K steps, random draw -> rerank: ours 8/29/45 -> 31/41/43,
# oracle 7/14/29 -> 17/29/44).
# From four times the keypoint pairs a method refines, it keeps the starts that collide least
# (start_pool: through thin walls, into the other hand). Chosen on seen objects only
# (scripts/tune_prior_start.py, results/tune_start_pool.json: eight seen objects, 128
# candidates, valid at 10/100/1K steps).
_PRIOR_START = InitConfig(start="prior", contacts="nearest", prior_rerank=True, start_pool=4)
# A start that is nearly a grasp needs a local search, not BimanGrasp's hot one (T0 = 18
# throws the retrieved pose away in the first hundred steps). Chosen on seen objects only
# (scripts/tune_prior_start.py, results/tune_prior_start.json: ours on six seen objects, 72
# candidates, valid at 10/100/1K steps 6/8/21 with the default schedule, 4/25/34 with this
# one, 3/22/33 at T0 = 0.5).
_PRIOR_ANNEALING = AnnealingConfig(temperature=2.0, step_size=0.002, switch_probability=0.2)

METHODS: dict[str, MethodConfig] = {
    "bimangrasp": MethodConfig(
        "bimangrasp", "random",
        description="BimanGrasp: random inflated-hull init, bimanual energy, 10K steps",
    ),
    "uni2bim": MethodConfig(
        "uni2bim", "random", energy=_INDEPENDENT,
        description="two independent single-hand optimisations (no hand-hand term, per-hand "
                    "force closure), combined afterwards",
    ),
    "ours": MethodConfig(
        "ours", "keypoints", keypoint_source="model", default_steps=1000,
        init_config=_PRIOR_START, annealing=_PRIOR_ANNEALING,
        description="predicted first + conditional second keypoints, grasp-ready start from "
                    "the grasp prior, bimanual refinement",
    ),
    "ours-ray": MethodConfig(
        "ours-ray", "keypoints", keypoint_source="model", default_steps=1000,
        description="ours with the paper's start: palm 5 cm out on the ray to the centre of "
                    "mass, open hand, random twist, random active contacts",
    ),
    "ours-draw": MethodConfig(
        "ours-draw", "keypoints", keypoint_source="model", default_steps=1000,
        init_config=replace(_PRIOR_START, prior_rerank=False), annealing=_PRIOR_ANNEALING,
        description="ours drawing the start's record at random among the 8 most similar "
                    "instead of the least penetrating",
    ),
    "ours-reach": MethodConfig(
        "ours-reach", "keypoints", keypoint_source="model", default_steps=1000,
        # its pool is the reach ranking (ReachConfig.oversample), not the collision one
        init_config=replace(_PRIOR_START, start_pool=1), annealing=_PRIOR_ANNEALING,
        reach=ReachConfig(),
        description="ours with the arms in generation: keypoint pairs and hand assignments "
                    "ranked by the arms' reachability field, which also enters the energy "
                    "(base-frame clouds only: the graph and bidex trials)",
    ),
    "ours-uni": MethodConfig(
        "ours-uni", "keypoints", keypoint_source="model", default_steps=1000,
        energy=_INDEPENDENT, init_config=_PRIOR_START, annealing=_PRIOR_ANNEALING,
        description="ours refined with single-hand energies",
    ),
    "ours-joint": MethodConfig(
        "ours-joint", "keypoints", keypoint_source="joint-model", default_steps=1000,
        init_config=_PRIOR_START, annealing=_PRIOR_ANNEALING,
        description="ours with keypoints from the joint (non-sequential) affordance ablation",
    ),
    "ours-normal": MethodConfig(
        "ours-normal", "keypoints", keypoint_source="model", default_steps=1000,
        init_config=_SURFACE_NORMAL,
        description="ours, each hand starting along the inward surface normal at its keypoint "
                    "instead of the ray to the centre of mass",
    ),
    "ddpm": MethodConfig(
        "ddpm", "poses", default_steps=1000,
        description="DDPM+Opt: samples of the object-conditioned grasp diffusion prior "
                    "(bidex train --model ddpm), bimanual refinement",
    ),
    "oracle": MethodConfig(
        "oracle", "keypoints", keypoint_source="labels", default_steps=1000,
        init_config=_PRIOR_START, annealing=_PRIOR_ANNEALING,
        description="ground-truth label keypoints, same start rule, optimiser and budget as "
                    "ours",
    ),
    "oracle-ray": MethodConfig(
        "oracle-ray", "keypoints", keypoint_source="labels", default_steps=1000,
        description="ground-truth label keypoints with the paper's ray start (as ours-ray)",
    ),
    "oracle-normal": MethodConfig(
        "oracle-normal", "keypoints", keypoint_source="labels", default_steps=1000,
        init_config=_SURFACE_NORMAL,
        description="oracle, each hand starting along the inward surface normal at its "
                    "keypoint",
    ),
}  # fmt: skip


def method_fingerprint(method: MethodConfig) -> str:
    """A short hash of everything in ``method`` that changes its results (init, keypoint
    source, energy, annealing, init config; not the name, text or default budget): stored
    evaluation records carry it, so editing a method's configuration invalidates them."""
    fields = asdict(method)
    for key in ("name", "description", "default_steps"):
        fields.pop(key)
    if fields["reach"] is None:  # methods without the arms hash as they did before it existed
        fields.pop("reach")
    text = json.dumps(fields, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def get_method(name: str, **overrides) -> MethodConfig:
    """Look up a method by name (``bidex synth --method``), optionally overriding fields."""
    if name not in METHODS:
        known = ", ".join(sorted(METHODS))
        raise KeyError(f"unknown method {name!r}; known methods: {known}")
    method = METHODS[name]
    return replace(method, **overrides) if overrides else method
