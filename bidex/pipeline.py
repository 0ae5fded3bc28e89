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
from dataclasses import dataclass, replace
from functools import lru_cache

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
