"""Build the grasp-ready start's prior (``bidex_refine.grasp_prior``) from a datagen dataset.

Each validated grasp of a shard contributes one record per hand: the hand's pose in the
surface frame of its label keypoint, its joints, and a descriptor of the surface there. Only
the objects asked for are read (the command passes the seen split: settings and priors are
learnt on seen objects, results reported on unseen and novel ones).

Shards judged under an older validation protocol, or labelled on another sampling of the
object's cloud, are still usable as *starts*: their grasps are put through the current
protocol's static test (no hand-object, hand-hand or within-hand overlap above its limits at
the grasp pose; the older protocol let fingers of one hand overlap) and their keypoints are
labelled again on the current cloud. Shards of the current protocol on the current cloud are
used as they are. The summary counts each case.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bidex_refine.grasp_prior import GraspPrior, PatchConfig


@dataclass(frozen=True)
class PriorBuildConfig:
    max_grasps_per_object: int = 64  # a seeded subsample: every object weighs about alike
    seed: int = 0
    patch: PatchConfig = PatchConfig()


def _read(path: Path, oid: str) -> tuple[dict, dict[str, np.ndarray]] | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            if "keypoints" not in data.files or "grasp_wrist_pos" not in data.files:
                return None
            arrays = {k: np.asarray(data[k]) for k in ("keypoints", "grasp_wrist_pos",
                                                        "grasp_wrist_rot", "grasp_joints",
                                                        "grasp_first_hand")}  # fmt: skip
    except Exception as exc:  # zip, EOF, JSON, missing entry: say which file
        raise ValueError(f"shard {path}: unreadable ({type(exc).__name__}: {exc})") from exc
    if header.get("object_id") != oid:
        raise ValueError(f"shard {path} holds {header.get('object_id')!r}, not {oid!r}")
    return header, arrays


def build_grasp_prior(data_dir: str | Path, object_ids: Sequence[str],
                      loader: Callable | None = None,
                      config: PriorBuildConfig = PriorBuildConfig(),
                      progress: bool = False) -> tuple[GraspPrior, dict]:  # fmt: skip
    """(prior, summary) from the shards of ``object_ids`` under ``data_dir`` (objects without
    a shard or without valid grasps are skipped); see the module docstring."""
    from tqdm import tqdm

    from bidex_affordance.datagen import check_parts, points_fingerprint, shard_path
    from bidex_affordance.labels import contact_keypoints
    from bidex_common.grasp import BimanualGrasp
    from bidex_sim_bridge.validator import PROTOCOL_VERSION, GraspValidator

    if loader is None:
        from bidex_common.objects import load_object as loader
    priors: list[GraspPrior] = []
    per_object: dict[str, int] = {}
    counts = {"current": 0, "rejudged": 0, "dropped_static": 0, "relabelled": 0}
    rng = np.random.default_rng(config.seed)
    for oid in tqdm(list(dict.fromkeys(object_ids)), desc="prior", unit="object",
                    disable=not progress):  # fmt: skip
        path = shard_path(Path(data_dir), oid)
        got = _read(path, oid) if path.is_file() else None
        if got is None or len(got[1]["keypoints"]) == 0:
            continue
        header, a = got
        g = len(a["keypoints"])
        take = np.sort(rng.choice(g, size=min(g, config.max_grasps_per_object), replace=False))
        a = {k: v[take] for k, v in a.items()}
        asset = loader(oid)
        check_parts(path, header, asset)  # a prior of grasps on other parts is no prior
        grasps = BimanualGrasp(a["grasp_wrist_pos"], a["grasp_wrist_rot"], a["grasp_joints"],
                               a["grasp_first_hand"], "object", oid)  # fmt: skip
        keypoints = a["keypoints"]
        if str(header.get("protocol_version")) != PROTOCOL_VERSION:
            ok = GraspValidator(asset).start_overlaps(grasps)["ok"]
            counts["rejudged"] += len(ok)
            counts["dropped_static"] += int((~ok).sum())
            grasps, keypoints = grasps[np.flatnonzero(ok)], keypoints[ok]
        else:
            counts["current"] += len(keypoints)
        if len(keypoints) == 0:
            continue
        if header.get("points_hash") != points_fingerprint(asset.points):
            keypoints = contact_keypoints(asset.points, asset.bbox_diagonal, grasps)
            counts["relabelled"] += len(keypoints)
        priors.append(GraspPrior.from_grasps(
            oid, asset.points, asset.normals, keypoints, grasps.wrist_pos, grasps.wrist_rot,
            grasps.joints, config.patch))  # fmt: skip
        per_object[oid] = len(keypoints)
    if not priors:
        raise ValueError(f"no validated grasps of the requested objects under {data_dir}")
    prior = GraspPrior.concatenate(priors)
    return prior, {"objects": len(per_object), "grasps": sum(per_object.values()),
                   "records": len(prior), **counts, "per_object": per_object}  # fmt: skip
