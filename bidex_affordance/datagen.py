"""Affordance dataset generation: synthesize, validate, label; one shard per object.

Shards are written atomically (temp file + rename) after every chunk of candidates, so an
interrupted run loses at most the chunk in progress, and a rerun skips finished shards. Runs
add up: chunk ``k`` of an object is always seeded ``seed * 1000 + k``, so a shard made with
fewer candidates but the same *generation* (every config field but ``candidates``) is
extended with its next chunks rather than redone (``--candidates 64`` today, 512 later, gives
the same shard as 512 at once). A manifest records the format version, the config and its
hash, and per-object counts. Labels are compact:
valid grasps and their keypoint indices; heatmaps are regenerated from the object's seeded
surface points when the dataset is loaded.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from bidex_affordance.labels import (
    LabelConfig,
    ObjectLabels,
    first_hand_target,
    label_object,
)
from bidex_common.processes import die_with_parent
from bidex_sim_bridge.validator import PROTOCOL_VERSION

DATASET_VERSION = 1


@dataclass(frozen=True)
class DatagenConfig:
    method: str = "bimangrasp"
    steps: int = 2000
    candidates: int = 512
    # candidates optimised together; also the unit of resumption. 32 costs the same per
    # candidate as 128 on this machine (0.27 vs 0.29 s per candidate per 200 steps, 1 thread)
    chunk: int = 32
    seed: int = 0
    labels: LabelConfig = field(default_factory=LabelConfig)

    def __post_init__(self) -> None:
        for name, low in (("steps", 0), ("candidates", 1), ("chunk", 1)):
            if int(getattr(self, name)) < low:
                raise ValueError(f"datagen {name} must be >= {low}, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return asdict(self)

    def hash(self) -> str:
        return _hash(self.to_dict())

    def generation(self) -> str:
        """The hash of everything that decides one chunk's grasps (``candidates`` only says
        how many chunks): shards of one generation extend each other."""
        return generation_of(self.to_dict())


def _hash(config: dict) -> str:
    blob = json.dumps({"version": DATASET_VERSION, **config}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def generation_of(config: dict) -> str:
    return _hash({k: v for k, v in config.items() if k != "candidates"})


def points_fingerprint(points: np.ndarray) -> str:
    """Hash of an object's sampled surface cloud: keypoints are indices into it, so labels
    are only valid for the very cloud they were made on (a resampled object breaks them)."""
    blob = np.ascontiguousarray(points, dtype=np.float32).tobytes()
    return hashlib.sha256(blob).hexdigest()[:16]


def _same_parts(header: dict, asset) -> bool:
    """The shard was made on ``asset``'s collision parts (shards from before the record are
    taken to be)."""
    stored = header.get("collision_hash")
    return stored is None or stored == asset.parts_hash


def check_parts(path: Path, header: dict, asset) -> None:
    """ValueError when a shard's grasps were made on other collision parts than ``asset``'s."""
    if not _same_parts(header, asset):
        raise ValueError(f"shard {path}: its grasps were made on other collision parts of "
                         f"{header['object_id']} than the ones loaded now (parts hash "
                         f"{header['collision_hash']} vs {asset.parts_hash}; "
                         "was it decomposed again?); rerun bidex datagen for it")


def _check_cloud(path: Path, header: dict, keypoints: np.ndarray, points: np.ndarray) -> None:
    """ValueError when a shard's keypoints cannot index ``points`` or were made on another
    cloud (shards from before the fingerprint are checked by index range only)."""
    stored = header.get("points_hash")
    if stored is not None and stored != points_fingerprint(points):
        raise ValueError(f"shard {path}: its keypoints index another point cloud of "
                         f"{header['object_id']} than the one loaded now (points hash "
                         f"{stored} vs {points_fingerprint(points)}); regenerate the shard")
    if keypoints.size and not (0 <= keypoints.min() and keypoints.max() < len(points)):
        raise ValueError(f"shard {path}: keypoint indices up to {keypoints.max()} for a "
                         f"cloud of {len(points)} points (was the object sampled "
                         "differently?)")  # fmt: skip


def shard_path(out_dir: Path, object_id: str) -> Path:
    return Path(out_dir) / "shards" / f"{object_id.replace('/', '_')}.npz"


def _read_shard_header(path: Path) -> dict | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            return json.loads(str(data["header"]))
    except Exception:  # a corrupt or foreign file is regenerated, never trusted
        return None


def _same_generation(header: dict | None, config: DatagenConfig) -> bool:
    return bool(header) and header.get("version") == DATASET_VERSION and (
        generation_of(header.get("config", {})) == config.generation())


def shard_is_done(out_dir: Path, object_id: str, config: DatagenConfig,
                  parts_hash: Callable[[str], str | None] | None = None) -> bool:  # fmt: skip
    """The shard holds at least ``config.candidates`` candidates of this generation (and,
    given ``parts_hash`` (object id -> its collision parts' hash, None when unknown), was made
    on the object's current collision parts)."""
    header = _read_shard_header(shard_path(out_dir, object_id))
    if not (_same_generation(header, config) and header["n_candidates"] >= config.candidates):
        return False
    stored = header.get("collision_hash")
    if stored is None or parts_hash is None:
        return True
    current = parts_hash(object_id)
    return current is None or current == stored


def _parts_hashes() -> Callable[[str], str | None]:
    """A memo of object id -> its collision parts' hash (None when it cannot be loaded, which
    its worker then records), for one run."""
    from bidex_common.objects import ObjectError, load_object

    memo: dict[str, str | None] = {}

    def parts_hash(object_id: str) -> str | None:
        if object_id not in memo:
            try:
                memo[object_id] = load_object(object_id).parts_hash
            except ObjectError:
                memo[object_id] = None
        return memo[object_id]

    return parts_hash


@dataclass
class _ShardState:
    """What a shard holds so far: its valid grasps with their keypoints, every candidate's
    energy, the validator's reasons and the compute spent."""

    grasps: object = None  # BimanualGrasp | None
    keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    energy: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    reasons: dict = field(default_factory=dict)
    wall_s: float = 0.0
    chunk_s: list = field(default_factory=list)  # worker seconds of each chunk since recorded


def _resume_point(out_dir: Path, asset, config: DatagenConfig) -> _ShardState:
    """The state of ``asset``'s shard that this config extends; empty when there is none, it
    is of another generation or was made on other collision parts, or it ends inside a chunk
    (a chunk's seed fixes all its candidates, so a partial one cannot be continued)."""
    from bidex_common.grasp import BimanualGrasp

    object_id = asset.id
    path = shard_path(out_dir, object_id)
    header = _read_shard_header(path)
    if (not _same_generation(header, config) or header["n_candidates"] % config.chunk
            or not _same_parts(header, asset)):  # fmt: skip
        return _ShardState()
    if str(header.get("protocol_version", "1")) != PROTOCOL_VERSION:
        # extending it would mix grasps judged under two protocols in one shard
        raise ValueError(f"{path}: its grasps were validated under protocol "
                         f"{header.get('protocol_version', '1')}, this validator is "
                         f"{PROTOCOL_VERSION}; run `bidex validate --dataset {out_dir}` first")
    state = _ShardState(reasons=dict(header["reasons"]), wall_s=float(header["wall_s"]),
                        chunk_s=list(header.get("chunk_s", [])))  # fmt: skip
    with np.load(path, allow_pickle=False) as d:
        if header["n_valid"]:
            state.grasps = BimanualGrasp(d["grasp_wrist_pos"], d["grasp_wrist_rot"],
                                         d["grasp_joints"], d["grasp_first_hand"], "object",
                                         object_id)  # fmt: skip
            state.keypoints = np.asarray(d["keypoints"], dtype=np.int64)
        # shards written before the per-candidate record hold no energies: NaN for those
        state.energy = (d["candidate_energy"] if "candidate_energy" in d.files
                        else np.full(header["n_candidates"], np.nan, np.float32))  # fmt: skip
    return state


def _clock() -> float:
    """Wall-clock seconds since the epoch: deadlines must hold across worker processes."""
    return time.time()


def _past(deadline: float | None) -> bool:
    return deadline is not None and _clock() >= deadline


def generate_shard(object_id: str, config: DatagenConfig, out_dir: str | Path,
                   threads: int = 1, deadline: float | None = None) -> dict | None:
    """Synthesize, validate and label the candidates of one object that its shard lacks, a
    chunk at a time, rewriting the shard after each chunk; the final header, or None when
    ``deadline`` passed before this call added a chunk, or ``{"object_id", "error"}`` when the
    object cannot be loaded (e.g. its collision geometry cannot be built). Only each chunk's
    new valid grasps are labelled (a grasp's keypoints do not depend on the others). No chunk
    starts after ``deadline`` (epoch seconds); one in progress finishes, so the shard stays
    extendable."""
    import torch

    from bidex_affordance.labels import contact_keypoints
    from bidex_affordance.synthesis import EnergyFilter, synthesize
    from bidex_common.grasp import BimanualGrasp
    from bidex_common.objects import ObjectError, load_object
    from bidex_refine.methods import get_method
    from bidex_refine.object_model import ObjectModel
    from bidex_sim_bridge.validator import GraspValidator, ValidationConfig

    if _past(deadline):
        return None
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    try:
        asset = load_object(object_id)
    except ObjectError as exc:  # one mesh that cannot be loaded must not end the whole run
        return {"object_id": object_id, "error": str(exc)}
    state = _resume_point(Path(out_dir), asset, config)
    n_done = len(state.energy)
    header = None
    if n_done < config.candidates:
        method = get_method(config.method)
        obj = ObjectModel.from_asset(asset)
        validator = GraspValidator(asset, ValidationConfig(threads=threads))
    for k in range(n_done // config.chunk, -(-config.candidates // config.chunk)):
        if _past(deadline):
            break
        n = min(config.chunk, config.candidates - k * config.chunk)
        t_chunk = time.perf_counter()
        res = synthesize(asset, method, config.steps, n, seed=config.seed * 1000 + k,
                         energy_filter=EnergyFilter(), progress=False, object_model=obj,
                         validator=validator)  # fmt: skip
        n_done += n
        state.energy = np.concatenate([state.energy, np.asarray(res.energy, np.float32)])
        for r in res.validation.reason:
            key = r or "success"
            state.reasons[key] = state.reasons.get(key, 0) + 1
        if res.validation.success.any():
            new = res.grasps[np.flatnonzero(res.validation.success)]
            new_kp = contact_keypoints(asset.points, asset.bbox_diagonal, new, config.labels)
            state.grasps = new if state.grasps is None else BimanualGrasp.concatenate(
                [state.grasps, new])  # fmt: skip
            state.keypoints = np.concatenate([state.keypoints, new_kp])
        state.chunk_s.append(round(time.perf_counter() - t_chunk, 3))
        header = write_shard(out_dir, asset, config, state.grasps, n_done, state.reasons,
                             state.wall_s + time.perf_counter() - t0, state.energy,
                             state.keypoints, state.chunk_s)  # fmt: skip
    if header is None and n_done < config.candidates:
        return None  # the deadline passed before the first missing chunk
    return header or _read_shard_header(shard_path(Path(out_dir), object_id))


def write_shard(out_dir: str | Path, asset, config: DatagenConfig, valid_grasps, n_candidates: int,
                reasons: dict[str, int], wall_s: float,
                candidate_energy: np.ndarray | None = None,
                keypoints: np.ndarray | None = None,
                chunk_s: Sequence[float] | None = None) -> dict:  # fmt: skip
    """Write the shard of ``asset`` atomically: its ``valid_grasps`` (or None) with their
    keypoints (``keypoints`` [G, 2] when the caller has them, else labelled here).
    ``candidate_energy``: every candidate's final pair energy, valid or not (NaN where a shard
    from before this record was extended). ``chunk_s``: the worker seconds of each chunk
    (those since the record began; ``bidex datagen --plan`` estimates from them)."""
    object_id = asset.id
    n_valid = 0 if valid_grasps is None else len(valid_grasps)
    # the header's config says how many candidates the shard holds, not how many were asked
    config = replace(config, candidates=n_candidates)
    header = {"version": DATASET_VERSION, "object_id": object_id, "config_hash": config.hash(),
              "config": config.to_dict(), "n_candidates": n_candidates, "n_valid": n_valid,
              "reasons": reasons, "wall_s": round(wall_s, 1),
              "points_hash": points_fingerprint(asset.points),
              "collision_hash": asset.parts_hash,
              "protocol_version": PROTOCOL_VERSION}  # fmt: skip
    if chunk_s is not None:
        header["chunk_s"] = [float(t) for t in chunk_s]
    arrays: dict[str, np.ndarray] = {}
    if candidate_energy is not None:
        arrays["candidate_energy"] = np.asarray(candidate_energy, dtype=np.float32)
    if n_valid:
        if keypoints is None:
            keypoints = label_object(asset, valid_grasps, config.labels).keypoints
        if len(keypoints) != n_valid:
            raise ValueError(f"{len(keypoints)} keypoint pairs for {n_valid} valid grasps")
        sigma = config.labels.sigma_factor * asset.bbox_diagonal
        arrays.update({f"grasp_{k}": v for k, v in valid_grasps.to_arrays().items()})
        arrays.update(keypoints=np.asarray(keypoints, dtype=np.int64), sigma=np.array(sigma))
    path = shard_path(Path(out_dir), object_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, header=np.array(json.dumps(header)), **arrays)
    tmp.replace(path)
    return header


def write_manifest(out_dir: Path, config: DatagenConfig, object_ids: Sequence[str],
                   failed: Mapping[str, str] | None = None) -> dict:  # fmt: skip
    """The manifest of every shard of this generation in ``out_dir`` (finished, or partial:
    fewer candidates than ``config`` asks for): this run's ``object_ids``
    first, then the shards earlier runs (other object lists) left there, which a rerun with a
    new list must not drop from the record. ``failed`` (object id -> reason) adds objects that
    could not be loaded to the manifest's ``failed`` list, which keeps the earlier runs' entries
    of this generation until the object has a shard."""
    manifest_path = Path(out_dir) / "manifest.json"
    failures: dict[str, str] = {}
    try:
        old = json.loads(manifest_path.read_text())
        if old.get("config_hash") == config.hash():
            failures = {f["object_id"]: f["reason"] for f in old.get("failed", [])}
    except (OSError, ValueError, KeyError, TypeError):
        pass  # no readable manifest yet: nothing to keep
    failures.update(failed or {})
    headers: dict[str, dict | None] = {oid: None for oid in object_ids}
    for oid in object_ids:
        headers[oid] = _read_shard_header(shard_path(out_dir, oid))
    for path in sorted((Path(out_dir) / "shards").glob("*.npz")):
        header = _read_shard_header(path)
        if header and header.get("object_id") not in headers:
            headers[header["object_id"]] = header
    rows = [{k: h[k] for k in ("object_id", "n_candidates", "n_valid", "reasons", "wall_s")}
            for h in headers.values() if _same_generation(h, config)]  # fmt: skip
    planned = set(object_ids) | {r["object_id"] for r in rows}
    done = sum(r["n_candidates"] >= config.candidates for r in rows)
    have_shard = {r["object_id"] for r in rows}
    failed_rows = [{"object_id": oid, "reason": reason} for oid, reason in sorted(failures.items())
                   if oid not in have_shard]  # fmt: skip
    manifest = {
        "version": DATASET_VERSION, "config": config.to_dict(), "config_hash": config.hash(),
        "generation": config.generation(),
        "objects_planned": len(planned), "objects_done": done,
        "objects_partial": len(rows) - done, "objects_failed": len(failed_rows),
        "n_candidates": sum(r["n_candidates"] for r in rows),
        "n_valid": sum(r["n_valid"] for r in rows),
        "compute_s": round(sum(r["wall_s"] for r in rows), 1), "shards": rows,
        "failed": failed_rows,
    }  # fmt: skip
    tmp = manifest_path.with_name(f"manifest.json.tmp{os.getpid()}")  # runs may share a dir
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    tmp.replace(manifest_path)
    return manifest


def plan_datagen(out_dir: str | Path, config: DatagenConfig, object_ids: Sequence[str],
                 workers: int = 2) -> dict:  # fmt: skip
    """What a run of ``config`` over ``object_ids`` still has to do, from the shards alone:
    chunks left (a shard that ends inside a chunk, or is of another generation, starts over),
    the measured shard time per chunk of this generation, and the implied compute.
    The cost per chunk is the median of the chunk timings the shards record (the recent
    chunks), else the shards' total time per chunk (older shards record no timings).
    Estimates are ``None`` until a chunk of this generation exists."""
    out = Path(out_dir)
    n_chunks = -(-config.candidates // config.chunk)
    left = 0
    have = started = 0
    spent_s, chunks_done, timings = 0.0, 0, []
    for oid in object_ids:
        header = _read_shard_header(shard_path(out, oid))
        if not _same_generation(header, config):
            left += n_chunks
            continue
        n = int(header["n_candidates"])
        spent_s += float(header["wall_s"])
        timings += header.get("chunk_s", [])
        chunks_done += -(-n // config.chunk)
        if n % config.chunk:  # cannot be extended (see _resume_point)
            left += n_chunks
            continue
        have += min(n, config.candidates)
        started += 1
        left += max(0, n_chunks - n // config.chunk)
    per_chunk = (float(np.median(timings)) if timings
                 else spent_s / chunks_done if chunks_done else None)  # fmt: skip
    worker_s = None if per_chunk is None else left * per_chunk
    return {
        "objects": len(object_ids), "objects_started": started,
        "objects_done": sum(1 for oid in object_ids if shard_is_done(out, oid, config)),
        "candidates": have, "candidates_planned": len(object_ids) * config.candidates,
        "chunks_left": left,
        "s_per_chunk": None if per_chunk is None else round(per_chunk, 1),
        "cost_from": ("chunk timings" if timings else "shard totals") if chunks_done else None,
        "chunk_timings": len(timings),
        "worker_hours_left": None if worker_s is None else round(worker_s / 3600, 2),
        "wall_hours_left": (None if worker_s is None
                            else round(worker_s / 3600 / max(workers, 1), 2)),  # fmt: skip
        "workers": workers,
    }  # fmt: skip


def run_datagen(out_dir: str | Path, config: DatagenConfig, object_ids: Sequence[str],
                workers: int = 2, backend: str = "local", address: str | None = None,
                progress: bool = True, on_shard: Callable[[dict], None] | None = None,
                deadline: float | None = None, order: str = "depth") -> dict:  # fmt: skip
    """Generate every missing shard; returns the manifest. Resumable and parallel.

    ``order="depth"`` finishes one object after another; ``"breadth"`` grows every object by
    one chunk per round (the shards are the same in the end: chunk k is seeded k), so a run
    cut short stays balanced across objects. With a ``deadline`` (epoch seconds) no chunk
    starts after it: the run ends with partial shards that a rerun extends (a time budget)."""
    if order not in ("depth", "breadth"):
        raise ValueError(f"order must be 'depth' or 'breadth', got {order!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n_chunks = -(-config.candidates // config.chunk)
    targets = ([config.candidates] if order == "depth" else
               [min(k * config.chunk, config.candidates) for k in range(1, n_chunks + 1)])
    failed: dict[str, str] = {}  # object id -> why it cannot be loaded; not retried this run
    parts_hash = _parts_hashes()
    try:
        for target in targets:
            if _past(deadline):
                break
            round_config = replace(config, candidates=target)
            desc = f"datagen {target}/{config.candidates}" if order == "breadth" else "datagen"
            _run_round(out, round_config, object_ids, workers, backend, address, progress,
                       on_shard, deadline, desc, manifest_config=config, failed=failed,
                       parts_hash=parts_hash)  # fmt: skip
    except KeyboardInterrupt:  # Ctrl-C: the chunks written so far are kept, and listed
        write_manifest(out, config, object_ids, failed)
        raise
    return write_manifest(out, config, object_ids, failed)


def _run_round(out: Path, config: DatagenConfig, object_ids: Sequence[str], workers: int,
               backend: str, address: str | None, progress: bool,
               on_shard: Callable[[dict], None] | None, deadline: float | None,
               desc: str, manifest_config: DatagenConfig,
               failed: dict[str, str] | None = None,
               parts_hash: Callable[[str], str | None] | None = None) -> None:  # fmt: skip
    """Bring every shard of ``object_ids`` to ``config.candidates`` (see run_datagen). The
    manifest, rewritten after each object, speaks of the whole run's ``manifest_config``
    (a breadth-first round's target is only a step toward it). Objects that cannot be loaded
    are added to ``failed`` (id -> reason); those already in it are not tried again."""
    failed = {} if failed is None else failed
    todo = [oid for oid in object_ids
            if oid not in failed and not shard_is_done(out, oid, config, parts_hash)]  # fmt: skip
    if not todo:
        return
    from tqdm import tqdm

    skipped = sum(oid in failed for oid in object_ids)
    bar = tqdm(total=len(object_ids), initial=len(object_ids) - len(todo) - skipped, desc=desc,
               unit="object", disable=not progress)  # fmt: skip

    postfix: dict[str, int] = {"failed": len(failed)} if failed else {}

    def done(header: dict | None) -> None:
        # the bar counts the objects that reached this round's target; the budget's leftovers
        # are counted apart, so a spent budget does not read "110/110"
        if header is None:  # nothing added before the deadline: the shard is as it was
            postfix["untouched"] = postfix.get("untouched", 0) + 1
            bar.set_postfix(postfix)
            return
        if "error" in header:  # recorded with its reason; the run goes on with the others
            failed[header["object_id"]] = header["error"]
            postfix["failed"] = len(failed)
            bar.write(f"skipped: {header['error']}")
            write_manifest(out, manifest_config, object_ids, failed)
            bar.set_postfix(postfix)
            if on_shard:
                on_shard(header)
            return
        if header["n_candidates"] >= config.candidates:
            bar.update(1)
        else:  # the deadline fell between two of its chunks
            postfix["partial"] = postfix.get("partial", 0) + 1
        write_manifest(out, manifest_config, object_ids, failed)
        postfix["valid"] = header["n_valid"]
        bar.set_postfix(postfix, refresh=False)
        if on_shard:
            on_shard(header)

    threads = max(1, (os.cpu_count() or 2) // max(workers, 1))
    if backend == "ray":
        _run_ray(todo, config, out, threads, address, done, deadline)
    elif workers <= 1:
        for oid in todo:
            done(generate_shard(oid, config, out, threads, deadline))
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from multiprocessing import get_context

        # spawn: forked torch/OpenMP state is not safe to reuse in children
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                                 initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            try:
                futures = [pool.submit(generate_shard, oid, config, out, threads, deadline)
                           for oid in todo]  # fmt: skip
                for fut in as_completed(futures):
                    done(fut.result())
            except BaseException:
                # Fail (or stop on Ctrl-C) now, not after every queued object has run: drop
                # the queue and end the workers' chunks in progress. Shards are rewritten
                # atomically after each chunk, so every shard stays as its last chunk left it.
                _stop_workers(pool, out)
                raise
    bar.close()


def _stop_workers(pool, out: Path) -> None:
    """Cancel ``pool``'s queue, end its workers (waiting until they are gone, so nothing writes
    after the caller's manifest) and remove the shard files they left half-written."""
    # the executor keeps no public handle on its processes; without it they finish their
    # chunks in the background
    workers_now = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers_now:
        process.terminate()
    for process in workers_now:
        process.join(10)
        for tmp in (out / "shards").glob(f"*.npz.tmp{process.pid}"):
            tmp.unlink(missing_ok=True)


def _run_ray(todo: Sequence[str], config: DatagenConfig, out: Path, threads: int,
             address: str | None, done: Callable[[dict | None], None],
             deadline: float | None = None) -> None:  # fmt: skip
    local = address in (None, "local")
    if local:
        # Ray turns 127.0.0.1 into the host's routable address and listens on every
        # interface, unless its single-machine mode (meant for macOS/Windows) is on, which
        # binds all its servers to loopback. Read at `import ray`, inherited by its processes.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--backend ray needs Ray: pip install 'bidex[ray]'") from exc
    started_here = not ray.is_initialized()
    if started_here:
        if local:  # a fresh Ray on this machine (its old in-process local_mode is gone)
            ray.init(num_cpus=os.cpu_count() or 2, include_dashboard=False,
                     log_to_driver=False, _node_ip_address="127.0.0.1")  # fmt: skip
        else:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=threads)(generate_shard)
        pending = [task.remote(oid, config, str(out), threads, deadline) for oid in todo]
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                done(ray.get(ready[0]))
        except BaseException:  # as the process pool: nothing left running on the cluster
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started_here:
            ray.shutdown()


def read_shard_labels(path: Path) -> tuple[dict, np.ndarray | None, float]:
    """(header, keypoint pairs or None for an object without valid grasps, sigma) of a shard;
    ValueError naming the file when it cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            if "keypoints" not in data.files:
                return header, None, 0.0
            return header, np.asarray(data["keypoints"], dtype=np.int64), float(data["sigma"])
    except Exception as exc:  # zip, EOF, JSON, missing entry: say which file
        raise ValueError(f"shard {path}: unreadable ({type(exc).__name__}: {exc}); "
                         "delete it and rerun bidex datagen") from exc


def load_samples(out_dir: str | Path, object_ids: Sequence[str] | None = None,
                 loader: Callable | None = None, second_target: str = "pair"
                 ) -> list[dict]:  # fmt: skip
    """Training samples from the shards (finished or partial: a budgeted run toward more
    candidates trains on what it has): per (valid grasp, hand order) one dict with
    points, normals, first_heatmap (the object's multi-centre map), first_index,
    second_heatmap (of ``second_target``, :data:`bidex_affordance.labels.SECOND_TARGETS`),
    first_side, object_id. ``loader`` maps an id to its ObjectAsset.

    ValueError, naming the file, for an unreadable shard, shards of more than one dataset
    generation (labels of different synthesis settings must not be mixed silently), or
    keypoints that do not index the object's point cloud, or grasps made on other collision
    parts than the object's."""
    if loader is None:
        from bidex_common.objects import load_object as loader

    out = Path(out_dir)
    paths = sorted((out / "shards").glob("*.npz"))
    samples: list[dict] = []
    generations: dict[str, Path] = {}
    for path in paths:
        header, keypoints, sigma = read_shard_labels(path)
        if object_ids is not None and header["object_id"] not in object_ids:
            continue
        generations.setdefault(generation_of(header.get("config", {})), path)
        if len(generations) > 1:
            first, other = generations.values()
            raise ValueError(f"shards of different dataset generations under {out}: {first} "
                             f"and {other}; train on one generation (bidex datagen "
                             "regenerates shards of another)")  # fmt: skip
        if keypoints is None:
            continue
        asset = loader(header["object_id"])
        pts = np.asarray(asset.points, dtype=np.float32)
        nrm = np.asarray(asset.normals, dtype=np.float32)
        _check_cloud(path, header, keypoints, np.asarray(asset.points))
        check_parts(path, header, asset)
        first = first_hand_target(pts, keypoints, sigma)
        labels = ObjectLabels(header["object_id"], keypoints, first, sigma)
        samples += [{"object_id": header["object_id"], "points": pts, "normals": nrm,
                     "first_heatmap": first, "second_target": second_target, **pair}
                    for pair in labels.second_samples(pts, second_target)]  # fmt: skip
    return samples


def shard_labels(out_dir: str | Path, asset) -> tuple[ObjectLabels, dict]:
    """(labels, shard header) of ``asset`` from its shard; ValueError saying why not (no
    shard, an unreadable one, no valid grasp, keypoints beyond the object's cloud, grasps made
    on other collision parts)."""
    path = shard_path(Path(out_dir), asset.id)
    if not path.is_file():
        raise ValueError(f"no shard for {asset.id} under {out_dir} (bidex datagen --objects "
                         f"{asset.id} makes one)")  # fmt: skip
    header, keypoints, sigma = read_shard_labels(path)
    if keypoints is None:
        raise ValueError(f"{asset.id}: none of its {header['n_candidates']} candidates is a "
                         f"validated grasp, so it has no labels ({path})")
    _check_cloud(path, header, keypoints, np.asarray(asset.points))
    check_parts(path, header, asset)
    points = np.asarray(asset.points, dtype=np.float64)
    return ObjectLabels(asset.id, keypoints, first_hand_target(points, keypoints, sigma),
                        sigma), header
