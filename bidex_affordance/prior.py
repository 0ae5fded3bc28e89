"""Build the grasp-ready start's prior (``bidex_refine.grasp_prior``) from a datagen dataset.

Each validated grasp of a shard contributes one record per hand: the hand's pose in the
surface frame of its label keypoint, its joints, and a descriptor of the surface there. Only
the objects asked for are read (the command passes the seen split: settings and priors are
learnt on seen objects, results reported on unseen and novel ones).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from bidex_refine.grasp_prior import GraspPrior, PatchConfig


def build_grasp_prior(data_dir: str | Path, object_ids: Sequence[str],
                      loader: Callable | None = None, config: PatchConfig = PatchConfig(),
                      progress: bool = False) -> tuple[GraspPrior, dict]:  # fmt: skip
    """(prior, summary) from the shards of ``object_ids`` under ``data_dir``. Objects without
    a shard or without valid grasps are skipped; a shard whose keypoints index another cloud
    than the object's current one is a ValueError (revalidate the dataset first)."""
    from tqdm import tqdm

    from bidex_affordance.datagen import _check_cloud, shard_path

    if loader is None:
        from bidex_common.objects import load_object as loader
    priors, used = [], {}
    for oid in tqdm(list(dict.fromkeys(object_ids)), desc="prior", unit="object",
                    disable=not progress):  # fmt: skip
        path = shard_path(Path(data_dir), oid)
        if not path.is_file():
            continue
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                if "keypoints" not in data.files or "grasp_wrist_pos" not in data.files:
                    continue
                arrays = {k: np.asarray(data[k]) for k in ("keypoints", "grasp_wrist_pos",
                                                            "grasp_wrist_rot", "grasp_joints")}
        except Exception as exc:  # zip, EOF, JSON, missing entry: say which file
            raise ValueError(f"shard {path}: unreadable ({type(exc).__name__}: {exc})") from exc
        if header.get("object_id") != oid:
            raise ValueError(f"shard {path} holds {header.get('object_id')!r}, not {oid!r}")
        if len(arrays["keypoints"]) == 0:
            continue
        asset = loader(oid)
        _check_cloud(path, header, arrays["keypoints"], asset.points)
        priors.append(GraspPrior.from_grasps(
            oid, asset.points, asset.normals, arrays["keypoints"], arrays["grasp_wrist_pos"],
            arrays["grasp_wrist_rot"], arrays["grasp_joints"], config))  # fmt: skip
        used[oid] = len(arrays["keypoints"])
    if not priors:
        raise ValueError(f"no validated grasps of the requested objects under {data_dir}")
    prior = GraspPrior.concatenate(priors)
    return prior, {"objects": len(used), "grasps": sum(used.values()), "records": len(prior),
                   "per_object": used}  # fmt: skip
