"""Re-judge a dataset's stored grasps under the current validation protocol.

A shard keeps only the grasps that the validator of its day accepted. When the protocol
changes (``bidex_sim_bridge.validator.PROTOCOL_VERSION``), every stored grasp is validated
again from its stored pose and joints; the survivors and their keypoints are written back
(atomically, as ``write_shard`` does) and the header records the protocol version, how many
grasps the shard held before and why the others failed now. Shards already at the current
version are skipped, so an interrupted run resumes where it stopped.

The survivors' keypoints are labelled again on the object's cloud as it is sampled now (the
shard's grasps are poses; its keypoints are indices into a cloud that a different trimesh,
scipy or manifold3d version samples differently), and the header's ``points_hash`` follows.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bidex_common.processes import die_with_parent


def _load(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    with np.load(path, allow_pickle=False) as data:
        return json.loads(str(data["header"])), {k: data[k] for k in data.files if k != "header"}


def shard_protocol(header: dict) -> str:
    """The protocol a shard's grasps were judged under ("1" for shards older than versions)."""
    return str(header.get("protocol_version", "1"))


def revalidate_shard(path: str | Path, threads: int = 1) -> dict:
    """Validate every stored grasp of one shard again and rewrite it with the survivors.

    Returns the per-object record: counts before/after, failure reasons, the deepest
    within-hand overlap among the rejected, and the worker seconds spent."""
    from bidex_affordance.datagen import points_fingerprint
    from bidex_affordance.labels import LabelConfig, label_object
    from bidex_common.grasp import BimanualGrasp
    from bidex_common.objects import load_object
    from bidex_sim_bridge.validator import PROTOCOL_VERSION, GraspValidator, ValidationConfig

    path = Path(path)
    header, arrays = _load(path)
    record = {"object_id": header["object_id"], "from_protocol": shard_protocol(header),
              "protocol_version": PROTOCOL_VERSION, "n_before": int(header["n_valid"])}
    if record["from_protocol"] == PROTOCOL_VERSION:  # done before: report that run's record
        done = header.get("revalidated", {})
        return {**record, "from_protocol": done.get("from_protocol", PROTOCOL_VERSION),
                "n_before": done.get("n_before", record["n_before"]),
                "n_after": record["n_before"], "reasons": done.get("reasons", {}),
                "skipped": True}
    t0 = time.perf_counter()
    reasons: dict[str, int] = {}
    self_mm: list[float] = []
    n_after = 0
    asset = load_object(header["object_id"])
    if "grasp_joints" in arrays:
        grasps = BimanualGrasp(arrays["grasp_wrist_pos"], arrays["grasp_wrist_rot"],
                               arrays["grasp_joints"], arrays["grasp_first_hand"], "object",
                               header["object_id"])  # fmt: skip
        res = GraspValidator(asset, ValidationConfig(threads=threads)).validate(grasps)
        keep = res.success
        for r in res.reason:
            if r:
                reasons[r] = reasons.get(r, 0) + 1
        self_mm = [float(x) for x in res.self_penetration_mm[np.isfinite(res.self_penetration_mm)]]
        n_after = int(keep.sum())
        for k in [k for k in arrays if k.startswith("grasp_") or k == "keypoints"]:
            arrays[k] = arrays[k][keep]
        if n_after:
            labels = label_object(asset, grasps[np.flatnonzero(keep)],
                                  LabelConfig(**header["config"].get("labels", {})))
            arrays["keypoints"] = np.asarray(labels.keypoints, dtype=np.int64)
            arrays["sigma"] = np.array(labels.sigma)
        if n_after == 0:
            for k in [k for k in arrays if k.startswith("grasp_") or k in ("keypoints", "sigma")]:
                del arrays[k]
    all_reasons = dict(header.get("reasons", {}))
    for r, n in reasons.items():  # the candidates that failed now count among the failures
        all_reasons[r] = all_reasons.get(r, 0) + n
    header["points_hash"] = points_fingerprint(asset.points)  # the cloud the keypoints index
    header = {**header, "n_valid": n_after, "protocol_version": PROTOCOL_VERSION,
              "reasons": all_reasons,
              "revalidated": {"from_protocol": record["from_protocol"],
                              "n_before": record["n_before"], "reasons": reasons}}
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, header=np.array(json.dumps(header)), **arrays)
    tmp.replace(path)
    self_arr = np.asarray(self_mm)
    return {**record, "n_after": n_after, "reasons": reasons,
            "self_penetration_mm": {
                "over_1": int((self_arr >= 1).sum()), "over_5": int((self_arr >= 5).sum()),
                "over_10": int((self_arr >= 10).sum()),
                "max": round(float(self_arr.max()), 3) if self_arr.size else None},
            "wall_s": round(time.perf_counter() - t0, 2)}


def revalidate_dataset(data_dir: str | Path, workers: int = 2,
                       object_ids: Sequence[str] | None = None,
                       progress: bool = True) -> list[dict]:  # fmt: skip
    """Revalidate every shard under ``data_dir`` (or those of ``object_ids``), ``workers``
    processes with one MuJoCo thread each; rewrites the manifest's counts afterwards."""
    from tqdm import tqdm

    data = Path(data_dir)
    paths = sorted((data / "shards").glob("*.npz"))
    if object_ids is not None:
        wanted = {oid.replace("/", "_") for oid in object_ids}
        paths = [p for p in paths if p.stem in wanted]
    if not paths:
        raise ValueError(f"no shards under {data / 'shards'}")
    records: list[dict] = []
    bar = tqdm(total=len(paths), desc="revalidate", unit="object", disable=not progress)
    if workers <= 1:
        for p in paths:
            records.append(revalidate_shard(p))
            bar.update(1)
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from multiprocessing import get_context

        with ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                                 initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(revalidate_shard, p) for p in paths]
            for fut in as_completed(futures):
                records.append(fut.result())
                bar.update(1)
                bar.set_postfix(kept=sum(r["n_after"] for r in records),
                                of=sum(r["n_before"] for r in records))
    bar.close()
    refresh_manifest(data)
    return sorted(records, key=lambda r: r["object_id"])


def refresh_manifest(data_dir: str | Path) -> dict:
    """Rewrite the manifest's per-shard counts from the shard headers (config unchanged) and
    record which protocol versions the shards were judged under."""
    data = Path(data_dir)
    path = data / "manifest.json"
    manifest = json.loads(path.read_text())
    versions: dict[str, int] = {}
    for row in manifest["shards"]:
        shard = data / "shards" / f"{row['object_id'].replace('/', '_')}.npz"
        if not shard.is_file():  # a manifest row whose shard is elsewhere: left as it is
            continue
        header, _ = _load(shard)
        row["n_valid"], row["reasons"] = header["n_valid"], header["reasons"]
        v = shard_protocol(header)
        versions[v] = versions.get(v, 0) + 1
    manifest["n_valid"] = sum(r["n_valid"] for r in manifest["shards"])
    manifest["protocol_versions"] = dict(sorted(versions.items()))
    tmp = path.with_name(f"manifest.json.tmp{os.getpid()}")
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    tmp.replace(path)
    return manifest
