"""Training and evaluation of the collaborative affordance model (paper section II-C).

Samples are dicts of numpy arrays: ``points`` [N, 3] (metres), ``normals`` [N, 3],
``first_heatmap`` [N] (multi-centre target in [0, 1]), ``first_index`` (a first-hand keypoint,
an index into the points), ``second_heatmap`` [N] (the second-hand target for that first
keypoint, of the kind ``second_target`` names, "pair" when absent:
:func:`bidex_affordance.labels.second_hand_targets`) and optionally ``object_id`` (samples
of one object share it and its cloud; evaluation then encodes each object once and scores its
first map once).

Training, per step: ``batch_size`` samples (epoch-wise shuffled), each subsampled to
``train_points`` random points that always keep the first keypoint (its coordinate is the
conditioning ``first_xyz``); per-point L1 loss on both heads, ``L = L1(first) + w L1(second)``,
each L1 reweighted per point so that a map's hot and cold mass count equally
(``point_weights``; plain means with ``weighting="none"``).
In joint mode the 2-channel joint output is trained against (first_heatmap, second_heatmap).
AdamW with a cosine learning-rate decay over the planned steps.

Every random choice of step ``s`` (batch, point subsets, FPS starts, ball-query priorities,
dropout) is seeded from ``(seed, s)``, so a run resumed from ``last.pt`` continues exactly like
an uninterrupted one. ``out_dir/last.pt`` is written every ``checkpoint_every`` steps and at the
end (atomically; it carries the optimiser state, step, history and the command), and
``out_dir/train_log.jsonl`` gets a line every ``log_every`` steps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from bidex_affordance.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from bidex_affordance.metrics import aggregate, heatmap_metrics
from bidex_affordance.model import AffordanceNet
from bidex_common.training import TrainingState, run_training

REQUIRED_KEYS = ("points", "normals", "first_heatmap", "first_index", "second_heatmap")
LAST = "last.pt"
LOG = "train_log.jsonl"


@dataclass
class TrainConfig:
    steps: int = 4000
    batch_size: int = 4
    lr: float = 1e-3
    min_lr_factor: float = 0.05  # cosine decay from lr to lr * min_lr_factor
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    grad_clip: float = 1.0  # max gradient norm (0: off)
    seed: int = 0
    train_points: int | None = None  # None: the model config's train_points
    second_weight: float = 1.0  # weight of the second-hand L1 term
    weighting: str = "balanced"  # per-point loss weights: "balanced", "heat" or "none"
    heat_weight: float = 100.0  # for weighting="heat": w_i = 1 + heat_weight * target_i
    loss: str = "l1"  # "l1" (paper) or "bce" (binary cross-entropy on the logits, same weights)
    checkpoint_every: int = 200
    log_every: int = 20


def check_samples(samples: Sequence[dict]) -> None:
    """ValueError naming the first malformed sample."""
    if len(samples) == 0:
        raise ValueError("no training samples")
    for i, s in enumerate(samples):
        missing = [k for k in REQUIRED_KEYS if k not in s]
        if missing:
            raise ValueError(f"sample {i}: missing keys {missing}")
        n = np.shape(s["points"])[0] if np.ndim(s["points"]) == 2 else -1
        if n < 1 or np.shape(s["points"]) != (n, 3) or np.shape(s["normals"]) != (n, 3):
            raise ValueError(f"sample {i}: points/normals must be [N, 3]")
        for k in ("first_heatmap", "second_heatmap"):
            if np.shape(s[k]) != (n,):
                raise ValueError(f"sample {i}: {k} must be [N]={n}, got {np.shape(s[k])}")
        if not 0 <= int(s["first_index"]) < n:
            raise ValueError(f"sample {i}: first_index {s['first_index']} out of range")
        for k in ("points", "normals", "first_heatmap", "second_heatmap"):
            if not np.isfinite(s[k]).all():  # one NaN would poison every weight it reaches
                raise ValueError(f"sample {i}: {k} is not finite")


#: TrainConfig fields that a resumed run may change: they do not alter what is computed
RESUMABLE_CHANGES = ("checkpoint_every", "log_every")


def _target_tag(sample: dict) -> str:
    # "pair" samples hash as they did before the second-target choice existed, so runs
    # started then still resume
    kind = sample.get("second_target", "pair")
    return "" if kind == "pair" else f"|{kind}"


def samples_fingerprint(samples: Sequence[dict]) -> str:
    """A hash of what training fits: each sample's object, keypoints, side and second-hand
    target kind, and every distinct first-hand target (shared per object), so that a resumed
    run notices labels that changed under it, e.g. a new first-hand target definition at the
    same count."""
    import hashlib

    h = hashlib.sha1()
    seen: set[int] = set()
    for s in samples:
        h.update(f"{s.get('object_id')}|{s['first_index']}|{s.get('second_index')}|"
                 f"{s.get('first_side')}{_target_tag(s)};".encode())
        first = s["first_heatmap"]
        if id(first) not in seen:
            seen.add(id(first))
            h.update(np.ascontiguousarray(first, dtype=np.float32).tobytes())
    return h.hexdigest()[:16]


def _changed_settings(extra: dict, cfg: TrainConfig, num_samples: int,
                      fingerprint: str) -> list[str]:  # fmt: skip
    """What differs between a train_state checkpoint's settings and this call's."""
    changed = []
    stored = extra.get("train_config")
    if isinstance(stored, dict):
        for key, value in asdict(cfg).items():
            if key not in RESUMABLE_CHANGES and key in stored and stored[key] != value:
                changed.append(f"{key} {stored[key]!r} -> {value!r}")
    if "num_samples" in extra and int(extra["num_samples"]) != num_samples:
        changed.append(f"num_samples {extra['num_samples']} -> {num_samples}")
    elif extra.get("samples_hash", fingerprint) != fingerprint:
        changed.append(f"the training samples (labels) {extra['samples_hash']} -> {fingerprint}")
    return changed


def _lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = min(1.0, (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
    lo = cfg.lr * cfg.min_lr_factor
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * t))


def _batch_indices(step: int, n: int, cfg: TrainConfig) -> list[int]:
    """Sample positions of one step: epoch-wise random permutations seeded by (seed, epoch)."""
    out = []
    for pos in range(step * cfg.batch_size, (step + 1) * cfg.batch_size):
        epoch, r = divmod(pos, n)
        out.append(int(np.random.default_rng([cfg.seed, 7, epoch]).permutation(n)[r]))
    return out


def make_batch(samples: Sequence[dict], indices: Sequence[int], train_points: int,
               rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """Stack random point subsets (each keeping its first keypoint) into batch tensors."""
    tp = min(train_points, min(len(samples[i]["points"]) for i in indices))
    cols = {k: [] for k in ("points", "normals", "first", "second", "first_xyz")}
    for i in indices:
        s = samples[i]
        n, fi = len(s["points"]), int(s["first_index"])
        sub = rng.permutation(n)[:tp]
        if fi not in sub:
            sub[rng.integers(tp)] = fi
        pts = np.asarray(s["points"], dtype=np.float32)
        cols["points"].append(pts[sub])
        cols["normals"].append(np.asarray(s["normals"], dtype=np.float32)[sub])
        cols["first"].append(np.asarray(s["first_heatmap"], dtype=np.float32)[sub])
        cols["second"].append(np.asarray(s["second_heatmap"], dtype=np.float32)[sub])
        cols["first_xyz"].append(pts[fi])
    return {k: torch.from_numpy(np.stack(v)) for k, v in cols.items()}


def point_weights(target: torch.Tensor, weighting: str = "balanced",
                  heat_weight: float = 100.0) -> torch.Tensor:
    """Per-point loss weights [B, N], normalised to sum 1 per map.

    A plain mean L1 (``"none"``) on maps whose hot region covers ~1% of the points is
    minimised near "all zero" (the per-point median), where the sigmoid saturates and learning
    stalls. ``"balanced"`` gives the hot mass (sum of t_i) and the cold mass (sum of 1 - t_i) of
    each map half the weight each: w_i = t_i / sum t + (1 - t_i) / sum (1 - t); ``"heat"``
    uses w_i = 1 + heat_weight * t_i. The loss stays a per-point L1, only reweighted.
    """
    if weighting == "none":
        w = torch.ones_like(target)
    elif weighting == "heat":
        w = 1.0 + heat_weight * target
    elif weighting == "balanced":
        hot = target.sum(dim=-1, keepdim=True).clamp_min(1e-6)
        cold = (1.0 - target).sum(dim=-1, keepdim=True).clamp_min(1e-6)
        w = target / hot + (1.0 - target) / cold
    else:
        raise ValueError(f"weighting must be 'balanced', 'heat' or 'none', got {weighting!r}")
    return w / w.sum(dim=-1, keepdim=True)


def weighted_l1(pred: torch.Tensor, target: torch.Tensor, weighting: str = "balanced",
                heat_weight: float = 100.0) -> torch.Tensor:
    """Per-point L1 |pred - target| weighted by ``point_weights``, averaged over maps."""
    w = point_weights(target, weighting, heat_weight)
    return (w * (pred - target).abs()).sum(dim=-1).mean()


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, weighting: str = "balanced",
                 heat_weight: float = 100.0) -> torch.Tensor:
    w = point_weights(target, weighting, heat_weight)
    err = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return (w * err).sum(dim=-1).mean()


def compute_loss(model: AffordanceNet, batch: dict[str, torch.Tensor],
                 cfg: TrainConfig | None = None) -> tuple[torch.Tensor, float, float]:
    """Per-point (weighted) L1 on both heads: (total, first term, second term)."""
    cfg = cfg or TrainConfig()
    wkw = {"weighting": cfg.weighting, "heat_weight": cfg.heat_weight}
    f = model.encode(batch["points"], batch["normals"])
    if model.config.mode == "joint":
        z = model.joint_logits(f)
        z1, z2 = z[..., 0], z[..., 1]
    else:
        z1 = model.first_logits(f)
        z2 = model.second_logits(f, batch["points"], batch["first_xyz"])
    if cfg.loss == "bce":
        l1 = weighted_bce(z1, batch["first"], **wkw)
        l2 = weighted_bce(z2, batch["second"], **wkw)
    elif cfg.loss == "l1":
        l1 = weighted_l1(torch.sigmoid(z1), batch["first"], **wkw)
        l2 = weighted_l1(torch.sigmoid(z2), batch["second"], **wkw)
    else:
        raise ValueError(f"loss must be 'l1' or 'bce', got {cfg.loss!r}")
    return l1 + cfg.second_weight * l2, l1.item(), l2.item()


def train(model: AffordanceNet, samples: Sequence[dict], config: TrainConfig | None = None,
          out_dir: str | Path = "out/affordance", resume: bool = True, progress: bool = True,
          command: str | None = None, stop_after: int | None = None) -> dict:
    """Train ``model`` in place; checkpoints in ``out_dir/last.pt``. Returns losses and steps.

    With ``resume`` and an existing ``last.pt`` the weights, optimiser state and step count are
    restored first; its model config, training config (but the logging and checkpoint
    cadence) and number of samples must equal this call's, else CheckpointError: a resumed run
    is only the same run with the same settings. Without ``resume`` an old ``last.pt`` is
    deleted first, so an early interruption cannot leave it to be resumed later.
    ``stop_after``: run at most this many steps in this call (time-sliced training; the next
    call resumes), checkpointing where it stops. ``command`` is stored for provenance.
    """
    cfg = config or TrainConfig()
    check_samples(samples)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    last = out_dir / LAST
    total = int(cfg.steps)
    tp = cfg.train_points or model.config.train_points
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    state = TrainingState()
    fingerprint = samples_fingerprint(samples)
    if resume and last.exists():
        ck_model, ck_config, extra = load_checkpoint(last)
        if ck_config != model.config:
            raise CheckpointError(f"checkpoint {last}: model config differs from the model "
                                  f"being trained ({ck_config} vs {model.config})")
        changed = _changed_settings(extra, cfg, len(samples), fingerprint)
        if changed:
            raise CheckpointError(f"checkpoint {last}: cannot resume a run with other settings "
                                  f"({'; '.join(changed)}); use the same ones, or start "
                                  "fresh (--fresh)")  # fmt: skip
        model.load_state_dict(ck_model.state_dict())
        if "optimizer" in extra:
            opt.load_state_dict(extra["optimizer"])
        state = TrainingState(int(extra.get("step", 0)), float(extra.get("seconds", 0.0)),
                              list(extra.get("history", [])))  # fmt: skip
    else:  # a fresh run starts a fresh log and leaves no old state to resume
        (out_dir / LOG).unlink(missing_ok=True)
        last.unlink(missing_ok=True)
    start_step = state.step
    state.saved_step = state.step if last.exists() else -1

    def save() -> None:
        save_checkpoint(last, model, model.config, {
            "kind": "train_state", "step": state.step, "total_steps": total,
            "epoch": state.step * cfg.batch_size / len(samples), "train_config": asdict(cfg),
            "optimizer": opt.state_dict(), "history": state.history, "command": command,
            "num_samples": len(samples), "samples_hash": fingerprint,
            "seconds": state.elapsed_s,
        })

    def loss_at(step: int) -> tuple[torch.Tensor, dict[str, float]]:
        rng = np.random.default_rng([cfg.seed, 11, step])
        torch.manual_seed(cfg.seed * 1_000_003 + step)
        batch = make_batch(samples, _batch_indices(step, len(samples), cfg), tp, rng)
        loss, l1, l2 = compute_loss(model, batch, cfg)
        return loss, {"loss_first": l1, "loss_second": l2}

    run_s = run_training(model, opt, state, total_steps=total,
                         lr_at=lambda k: _lr_at(k, total, cfg), loss_at=loss_at, save=save,
                         checkpoint=last, log_path=out_dir / LOG, log_every=cfg.log_every,
                         checkpoint_every=cfg.checkpoint_every, grad_clip=cfg.grad_clip,
                         stop_after=stop_after, progress=progress, desc="train")  # fmt: skip
    final = state.history[-1] if state.history else {}
    return {
        "step": state.step, "start_step": start_step, "total_steps": total,
        "loss": final.get("loss", math.nan), "loss_first": final.get("loss_first", math.nan),
        "loss_second": final.get("loss_second", math.nan), "history": state.history,
        "checkpoint": str(last), "seconds": state.elapsed_s, "seconds_this_run": run_s,
    }


# ----------------------------------------------------------------------------- evaluation


def _groups(samples: Sequence[dict]) -> list[list[int]]:
    """Sample indices grouped by object (``object_id``, else the identity of the points)."""
    keys: dict = {}
    for i, s in enumerate(samples):
        key = ("id", s["object_id"]) if "object_id" in s else ("arr", id(s["points"]))
        keys.setdefault(key, []).append(i)
    return list(keys.values())


@torch.no_grad()
def evaluate(model: AffordanceNet, samples: Sequence[dict], conditioning: str = "gt",
             pred_target: str = "own", chunk: int = 16, return_rows: bool = False) -> dict:
    """Table II metrics on full clouds (``heatmap_metrics``, aggregated with nanmean).

    ``first``: the first-hand map against ``first_heatmap``, once per object. ``second``: per
    sample, the second map conditioned on the ground-truth ``first_index`` (``"gt"``) or on the
    model's own argmax first keypoint (``"pred"``), against the sample's ``second_heatmap``
    (``pred_target="own"``), or, with ``pred_target="nearest"``, against the second map of the
    object's sample whose first keypoint lies nearest to the predicted one (scored once per
    object; ``first_gap`` = that sample's first keypoint's distance from the predicted one, in
    bounding-box diagonals). In joint mode the second map does not depend on the conditioning.
    With ``return_rows`` the per-object first rows and per-sample second rows come back too,
    each with its ``object_id`` (for confidence intervals over objects).
    """
    if conditioning not in ("gt", "pred"):
        raise ValueError(f"conditioning must be 'gt' or 'pred', got {conditioning!r}")
    if pred_target not in ("own", "nearest"):
        raise ValueError(f"pred_target must be 'own' or 'nearest', got {pred_target!r}")
    check_samples(samples)
    was_training = model.training
    model.eval()
    first_rows, second_rows = [], []
    try:
        for number, group in enumerate(_groups(samples)):
            s0 = samples[group[0]]
            tag = {"object_id": str(s0.get("object_id", f"object{number}"))}
            pts = torch.from_numpy(np.asarray(s0["points"], dtype=np.float32))[None]
            nrm = torch.from_numpy(np.asarray(s0["normals"], dtype=np.float32))[None]
            f = model.encode(pts, nrm)
            h1 = model.first_heatmap(f)[0]
            first_rows.append(heatmap_metrics(h1.numpy(), np.asarray(s0["first_heatmap"])) | tag)
            if conditioning == "pred":
                ip = int(h1.argmax())
                extra = dict(tag)
                if pred_target == "nearest":
                    gt = np.array([int(samples[i]["first_index"]) for i in group])
                    d = np.linalg.norm(pts[0, gt].numpy() - pts[0, ip].numpy(), axis=1)
                    targets = [samples[group[int(d.argmin())]]["second_heatmap"]]
                    diag = float((pts[0].amax(0) - pts[0].amin(0)).norm())
                    extra["first_gap"] = float(d.min()) / diag  # how far that label is
                else:
                    targets = [samples[i]["second_heatmap"] for i in group]
                h2 = model.second_heatmap(f, pts, pts[:, ip])[0].numpy()
                second_rows += [heatmap_metrics(h2, np.asarray(t)) | extra for t in targets]
                continue
            for c in range(0, len(group), chunk):
                part = group[c:c + chunk]
                fi = torch.tensor([int(samples[i]["first_index"]) for i in part])
                b = len(part)
                h2 = model.second_heatmap(f.expand(b, -1, -1), pts.expand(b, -1, -1),
                                          pts[0, fi]).numpy()
                second_rows += [heatmap_metrics(h2[j], np.asarray(samples[i]["second_heatmap"]))
                                | tag for j, i in enumerate(part)]
    finally:
        model.train(was_training)
    out = {"conditioning": conditioning, "num_objects": len(first_rows),
           "num_pairs": len(second_rows), "first": aggregate(first_rows),
           "second": aggregate(second_rows)}
    if return_rows:
        out["first_rows"], out["second_rows"] = first_rows, second_rows
    return out
