"""DDPM+Opt baseline: a denoising diffusion model over bimanual grasp poses (paper Table I).

The model learns p(pose | object) from the validated grasps of the training split; its samples
initialise the bimanual optimizer, which refines them for 1K steps (``ddpm`` method).

**Pose vector** (62 = 2 hands (right, left) x (translation 3 + 6D rotation 6 + 22 joints), the
layout of ``bidex_refine.hand_pair``). Two normalisations are applied in turn:

1. *Object frame* (``pose_vector``): wrist translations become ``(t - com) / scale`` with
   ``com`` the object's centre of mass and ``scale`` its bounding-box half-diagonal, so objects
   of 0.2-0.7 m span about [-1, 1]. The 6D rotation (first two matrix columns, Zhou et al.)
   and the joints (radians) are left as they are. ``load_grasp_dataset`` returns poses in
   this form.
2. *Standardisation*: every one of the 62 dimensions is shifted and scaled by its mean and
   standard deviation over the training poses (``pose_stats``; std clamped at ``min_std``).
   The stats live in the model as buffers (``pose_mean``, ``pose_std``) and are stored in the
   checkpoint; the diffusion runs on standardised vectors.

**Network.** The object encoder is a PointNet (shared per-point MLP, LayerNorm + GELU, then a
max-pool and a linear projection to ``embed_dim``) on ``object_points`` (1024) farthest-point
samples of the surface (xyz in the same normalised frame as the translations, plus normals).
The noise predictor eps(x_t, t, e) is a residual MLP: the 62-dim input is projected to
``hidden``, then ``depth`` pre-LayerNorm residual blocks whose normalised input is modulated
(FiLM scale and shift) by a condition vector made from a sinusoidal embedding of t and the
object embedding e; the output layer starts at zero.

**Diffusion.** ``timesteps`` (100) steps, linear beta schedule (Ho et al.'s 1e-4..0.02 for
T = 1000, rescaled by 1000 / T so that it destroys the signal for any T) or cosine (Nichol and
Dhariwal); standard epsilon-prediction MSE. Linear is the default: on the synthetic two-mode
task it reached 98% of samples on a mode in 400 steps where cosine reached about 50%. The
cosine schedule ends with beta = ``max_beta`` (0.999), whose first reverse step divides the
noise-prediction error by sqrt(1 - 0.999); without ``clip_denoised`` (e.g. 5) its samples
explode, with it they are still slower to train. Sampling is batched ancestral DDPM sampling
with the posterior variance; ``steps < timesteps`` respaces the schedule (a strided
subsequence of timesteps with the betas that reproduce its cumulative alphas). The predicted
x0 can be clipped to ``clip_denoised`` standard deviations (0: off). The result is
de-standardised, mapped back to metres, the 6D rotations are projected onto rotations by
Gram-Schmidt (det +1) and the joints are clipped to the hand's limits.

**Training** (``train_ddpm``): each step draws ``batch`` (object, grasp) pairs, either objects
uniformly (each object counts the same however many valid grasps it has; the batch comes from
``objects_per_step`` distinct objects, because encoding a 1024-point cloud costs far more than
denoising a pose) or grasps uniformly; one of ``fps_views`` precomputed FPS subsets per object
(view 0, starting at point 0, is the one used at inference; the others start at seeded random
points); a uniform timestep per pair. AdamW,
linear warm-up then cosine decay, gradient clipping. All randomness of step s is seeded from
(seed, s), so a resumed run continues like an uninterrupted one. ``out_dir/last.pt`` is written
atomically every ``checkpoint_every`` steps and at the end, with the format version, model
config, normalisation stats, step, optimiser state, history and a fingerprint of the dataset
(grasps per object); a file that is not a readable checkpoint of this format or that does not
match the model or dataset being trained raises ``CheckpointError`` (a ValueError) naming it.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from bidex_affordance.checkpoint import (
    CheckpointError,
    atomic_torch_save,
    load_torch_payload,
    load_weights,
)
from bidex_affordance.model import farthest_point_sample
from bidex_common.hand import SIDES, finger_joint_limits
from bidex_common.training import TrainingState, run_training

FORMAT = "bidex-ddpm"
FORMAT_VERSION = 1
HAND_DIM = 31  # translation 3 + 6D rotation 6 + joints 22
POSE_DIM = 2 * HAND_DIM
N_JOINTS = 22
LAST = "last.pt"
LOG = "train_log.jsonl"
SCHEDULES = ("cosine", "linear")


# ----------------------------------------------------------------------------- configs


@dataclass(frozen=True)
class DDPMConfig:
    """Model and diffusion hyper-parameters (stored in the checkpoint)."""

    timesteps: int = 100
    schedule: str = "linear"  # "linear" or "cosine" (see the module doc)
    cosine_s: float = 0.008  # cosine schedule offset
    linear_beta: tuple[float, float] = (1e-4, 0.02)  # for T = 1000; rescaled by 1000 / T
    max_beta: float = 0.999
    object_points: int = 1024  # FPS points fed to the encoder
    use_normals: bool = True
    encoder_widths: tuple[int, ...] = (64, 128, 256)  # shared per-point MLP
    embed_dim: int = 256  # object embedding
    time_dim: int = 128  # sinusoidal time embedding
    hidden: int = 256  # residual MLP width (1.4M parameters, a 6 MB checkpoint; 512: 20 MB)
    depth: int = 4  # residual blocks
    dropout: float = 0.0
    clip_denoised: float = 0.0  # clip predicted x0 to +- this many stds while sampling (0: off)
    min_std: float = 1e-2  # floor of the per-dimension std of the pose standardisation

    def __post_init__(self):
        if self.timesteps < 2:
            raise ValueError(f"timesteps must be >= 2, got {self.timesteps}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.object_points < 1 or self.embed_dim < 1 or self.hidden < 1 or self.depth < 1:
            raise ValueError("object_points, embed_dim, hidden and depth must be positive")
        if self.time_dim < 2 or self.time_dim % 2:
            raise ValueError(f"time_dim must be even and >= 2, got {self.time_dim}")
        if not self.encoder_widths or min(self.encoder_widths) < 1:
            raise ValueError("encoder_widths needs at least one positive width")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("dropout must be in [0, 1)")
        if self.clip_denoised < 0 or self.min_std <= 0:
            raise ValueError("clip_denoised must be >= 0 and min_std > 0")
        if len(self.linear_beta) != 2 or not 0 < self.linear_beta[0] < self.linear_beta[1]:
            raise ValueError(f"linear_beta must be (low, high), 0 < low < high: {self.linear_beta}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DDPMConfig:
        """Inverse of ``to_dict`` (JSON lists become tuples); unknown keys raise ValueError."""
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown DDPMConfig keys: {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@dataclass(frozen=True)
class DDPMTrainConfig:
    steps: int = 10_000
    lr: float = 1e-3
    batch: int = 256
    seed: int = 0
    checkpoint_every: int = 500
    warmup_steps: int = 100
    min_lr_factor: float = 0.05  # cosine decay from lr to lr * min_lr_factor
    weight_decay: float = 1e-4
    grad_clip: float = 1.0  # max gradient norm (0: off)
    sampling: str = "object"  # "object": objects uniformly, then a grasp; "grasp": grasps
    objects_per_step: int = 16  # "object" sampling: the batch comes from this many objects
    fps_views: int = 4  # precomputed FPS subsets per object (view 0 = the inference one)
    log_every: int = 50

    def __post_init__(self):
        if self.steps < 0 or self.batch < 1 or self.lr <= 0 or self.fps_views < 1:
            raise ValueError("need steps >= 0, batch >= 1, lr > 0 and fps_views >= 1")
        if self.checkpoint_every < 1 or self.log_every < 1 or self.objects_per_step < 1:
            raise ValueError("checkpoint_every, log_every and objects_per_step must be positive")
        if self.sampling not in ("object", "grasp"):
            raise ValueError(f"sampling must be 'object' or 'grasp', got {self.sampling!r}")


# ----------------------------------------------------------------------------- pose vectors


def object_frame(asset) -> tuple[np.ndarray, float]:
    """(centre [3], scale) of the pose normalisation: the COM and the bbox half-diagonal."""
    return np.asarray(asset.com, dtype=np.float64).reshape(3), float(asset.bbox_diagonal) / 2


def pose_vector(wrist_pos, wrist_rot, joints, com, scale: float) -> np.ndarray:
    """[G,2,3], [G,2,3,3], [G,2,22] (object frame, metres) -> [G, 62] float32, translations
    as (t - com) / scale, then the 6D rotation (first two columns) and the joints, per hand."""
    pos = (np.asarray(wrist_pos, dtype=np.float64) - np.asarray(com).reshape(1, 1, 3)) / scale
    rot = np.asarray(wrist_rot, dtype=np.float64)
    r6 = np.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)
    q = np.asarray(joints, dtype=np.float64)
    return np.concatenate([pos, r6, q], axis=-1).reshape(len(pos), POSE_DIM).astype(np.float32)


def gram_schmidt(r6: np.ndarray) -> np.ndarray:
    """[..., 6] (two columns) -> [..., 3, 3] rotations, det +1 (degenerate inputs get a
    perpendicular helper axis instead of NaNs)."""
    r6 = np.asarray(r6, dtype=np.float64)
    a1, a2 = r6[..., :3], r6[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = np.where(n1 > 1e-9, a1 / np.maximum(n1, 1e-12), [1.0, 0.0, 0.0])
    u = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
    n2 = np.linalg.norm(u, axis=-1, keepdims=True)
    helper = np.where(np.abs(b1[..., :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    fallback = np.cross(b1, helper)
    fallback /= np.linalg.norm(fallback, axis=-1, keepdims=True)
    b2 = np.where(n2 > 1e-9, u / np.maximum(n2, 1e-12), fallback)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def joint_limits() -> np.ndarray:
    """[2, 22, 2] (right, left) lower/upper finger joint limits."""
    return np.stack([finger_joint_limits(side) for side in SIDES])


def split_pose_vector(vec: np.ndarray, com, scale: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Inverse of ``pose_vector`` (with rotation projection and joint clipping):
    [n, 62] -> wrist_pos [n,2,3] (metres), wrist_rot [n,2,3,3], joints [n,2,22]."""
    v = np.asarray(vec, dtype=np.float64).reshape(-1, 2, HAND_DIM)
    pos = v[..., :3] * scale + np.asarray(com, dtype=np.float64).reshape(1, 1, 3)
    rot = gram_schmidt(v[..., 3:9])
    lim = joint_limits()
    joints = np.clip(v[..., 9:], lim[None, :, :, 0], lim[None, :, :, 1])
    return pos, rot, joints


def grasp_entry(asset, wrist_pos, wrist_rot, joints) -> dict:
    """One training-set entry for ``asset`` and its grasps (object frame, metres)."""
    com, scale = object_frame(asset)
    poses = pose_vector(wrist_pos, wrist_rot, joints, com, scale)
    if not np.isfinite(poses).all():
        raise ValueError(f"object {asset.id}: grasp poses contain NaN or inf")
    return {"object_id": asset.id, "points": np.asarray(asset.points, dtype=np.float32),
            "normals": np.asarray(asset.normals, dtype=np.float32), "poses": poses,
            "com": com, "scale": scale}  # fmt: skip


def load_grasp_dataset(data_dir: str | Path, object_ids: Sequence[str] | None = None,
                       loader: Callable | None = None) -> list[dict]:  # fmt: skip
    """Valid grasps of the datagen shards under ``data_dir/shards``, one entry per object:
    dict(object_id, points [N,3], normals [N,3], poses [G,62] in the object frame of
    ``pose_vector`` (not yet standardised), com [3], scale). Objects not in ``object_ids`` (when
    given) and shards without valid grasps are skipped; an unreadable shard raises ValueError
    naming the file. ``loader`` maps an id to its ObjectAsset (default: the library)."""
    if loader is None:
        from bidex_common.objects import load_object as loader

    wanted = None if object_ids is None else set(object_ids)
    out: list[dict] = []
    for path in sorted((Path(data_dir) / "shards").glob("*.npz")):
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                oid = header["object_id"]
                if wanted is not None and oid not in wanted:
                    continue
                if "grasp_wrist_pos" not in data.files:
                    continue  # an object without valid grasps
                arrays = [data[f"grasp_{k}"] for k in ("wrist_pos", "wrist_rot", "joints")]
        except Exception as exc:
            raise ValueError(f"grasp shard {path} is not readable: {type(exc).__name__}: "
                             f"{exc}") from exc  # fmt: skip
        g = len(arrays[0])
        shapes = [(g, 2, 3), (g, 2, 3, 3), (g, 2, N_JOINTS)]
        if g == 0:
            continue
        if [a.shape for a in arrays] != shapes:
            raise ValueError(f"grasp shard {path}: grasp arrays have shapes "
                             f"{[a.shape for a in arrays]}, expected {shapes}")  # fmt: skip
        out.append(grasp_entry(loader(oid), *arrays))
    return out


def check_dataset(dataset: Sequence[dict]) -> None:
    if len(dataset) == 0:
        raise ValueError("no training grasps (empty dataset)")
    for i, e in enumerate(dataset):
        missing = [k for k in ("object_id", "points", "normals", "poses", "com", "scale")
                   if k not in e]  # fmt: skip
        if missing:
            raise ValueError(f"dataset entry {i}: missing keys {missing}")
        p = np.shape(e["poses"])
        if len(p) != 2 or p[1] != POSE_DIM or p[0] < 1:
            raise ValueError(f"dataset entry {i} ({e['object_id']}): poses must be [G>=1, "
                             f"{POSE_DIM}], got {p}")  # fmt: skip
        n = np.shape(e["points"])
        if len(n) != 2 or n[1] != 3 or np.shape(e["normals"]) != n:
            raise ValueError(f"dataset entry {i} ({e['object_id']}): points/normals must be "
                             "[N, 3]")  # fmt: skip
        if not np.isfinite(e["poses"]).all():
            raise ValueError(f"dataset entry {i} ({e['object_id']}): poses not finite")


def pose_stats(dataset: Sequence[dict], min_std: float = 1e-2) -> dict[str, np.ndarray]:
    """Per-dimension mean and std [62] over all training poses (std floored at ``min_std``)."""
    allp = np.concatenate([np.asarray(e["poses"], dtype=np.float64) for e in dataset])
    return {"mean": allp.mean(0).astype(np.float32),
            "std": np.maximum(allp.std(0), min_std).astype(np.float32)}  # fmt: skip


def dataset_fingerprint(dataset: Sequence[dict]) -> dict[str, int]:
    return {str(e["object_id"]): int(len(e["poses"])) for e in dataset}


def object_cloud(points, normals, com, scale: float, n_points: int, start: int = 0
                 ) -> Tensor:  # fmt: skip
    """[n_points, 6] encoder input: FPS subset (from point ``start``) of the surface, xyz in the
    normalised object frame, plus normals."""
    pts = torch.as_tensor(np.asarray(points, dtype=np.float32))
    nrm = torch.as_tensor(np.asarray(normals, dtype=np.float32))
    n = pts.shape[0]
    if n > n_points:
        if start:  # farthest_point_sample starts at 0; roll the cloud for another start
            order = torch.roll(torch.arange(n), -int(start))
            pts, nrm = pts[order], nrm[order]
        idx = farthest_point_sample(pts[None], n_points)[0]
    else:  # fewer points than asked: repeat (max-pooling is unaffected by duplicates)
        idx = torch.arange(n_points) % n
    xyz = (pts[idx] - torch.as_tensor(np.asarray(com, dtype=np.float32))) / float(scale)
    return torch.cat([xyz, nrm[idx]], dim=-1)


# ----------------------------------------------------------------------------- schedule


def make_betas(config: DDPMConfig) -> Tensor:
    t = config.timesteps
    if config.schedule == "linear":
        k = 1000.0 / t
        b = torch.linspace(k * config.linear_beta[0], k * config.linear_beta[1], t,
                           dtype=torch.float64)  # fmt: skip
        return b.clamp(max=config.max_beta)
    s = config.cosine_s
    x = torch.linspace(0, t, t + 1, dtype=torch.float64)
    f = torch.cos((x / t + s) / (1 + s) * math.pi / 2) ** 2
    abar = f / f[0]
    return (1 - abar[1:] / abar[:-1]).clamp(max=config.max_beta)


def timestep_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding [B, dim] of integer timesteps [B] (transformer style)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, dtype=torch.float32) / half)
    ang = t.float()[:, None] * freqs[None]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


# ----------------------------------------------------------------------------- network


class PointNetEncoder(nn.Module):
    """Shared per-point MLP + max-pool: [B, N, 3 or 6] -> [B, embed_dim]."""

    def __init__(self, c_in: int, widths: Sequence[int], embed_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = c_in
        for w in widths:
            layers += [nn.Linear(c, w), nn.LayerNorm(w), nn.GELU()]
            c = w
        self.mlp = nn.Sequential(*layers)
        self.out = nn.Sequential(nn.Linear(c, embed_dim), nn.GELU(),
                                 nn.Linear(embed_dim, embed_dim))  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.mlp(x).amax(dim=1))


class ResBlock(nn.Module):
    """Pre-LayerNorm residual MLP block with FiLM conditioning."""

    def __init__(self, width: int, cond: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False)
        self.film = nn.Linear(cond, 2 * width)
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)
        self.drop = nn.Dropout(dropout)
        self.act = nn.SiLU()
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, h: Tensor, c: Tensor) -> Tensor:
        scale, shift = self.film(c).chunk(2, dim=-1)
        z = self.norm(h) * (1 + scale) + shift
        return h + self.fc2(self.drop(self.act(self.fc1(self.act(z)))))


class GraspDiffusion(nn.Module):
    """Object-conditioned DDPM over the standardised 62-dim bimanual pose vector."""

    def __init__(self, config: DDPMConfig = DDPMConfig()) -> None:
        super().__init__()
        self.config = config
        c = config
        self.encoder = PointNetEncoder(6 if c.use_normals else 3, c.encoder_widths, c.embed_dim)
        self.time_mlp = nn.Sequential(nn.Linear(c.time_dim, c.hidden), nn.SiLU(),
                                      nn.Linear(c.hidden, c.hidden))  # fmt: skip
        self.obj_proj = nn.Linear(c.embed_dim, c.hidden)
        self.inp = nn.Linear(POSE_DIM, c.hidden)
        self.blocks = nn.ModuleList([ResBlock(c.hidden, c.hidden, c.dropout)
                                     for _ in range(c.depth)])  # fmt: skip
        self.out_norm = nn.LayerNorm(c.hidden)
        self.out = nn.Linear(c.hidden, POSE_DIM)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.register_buffer("pose_mean", torch.zeros(POSE_DIM))
        self.register_buffer("pose_std", torch.ones(POSE_DIM))
        betas = make_betas(c)
        abar = torch.cumprod(1 - betas, dim=0)
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("alphas_cumprod", abar.float(), persistent=False)
        self._abar64 = abar  # float64 copy for the sampler's coefficients

    # --- pieces ------------------------------------------------------------------------
    def sample(self, asset, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`sample_grasps` of this model: the start poses of DDPM+Opt (the evaluation
        calls this, so the affordance package needs no import of the baseline)."""
        return sample_grasps(self, asset, n, seed)

    def set_stats(self, mean, std) -> None:
        mean = torch.as_tensor(np.asarray(mean, dtype=np.float32)).reshape(POSE_DIM)
        std = torch.as_tensor(np.asarray(std, dtype=np.float32)).reshape(POSE_DIM)
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std > 0).all()):
            raise ValueError("pose stats must be finite with std > 0")
        self.pose_mean.copy_(mean)
        self.pose_std.copy_(std)

    def stats(self) -> dict[str, np.ndarray]:
        return {"mean": self.pose_mean.numpy().copy(), "std": self.pose_std.numpy().copy()}

    def standardise(self, poses: Tensor) -> Tensor:
        return (poses - self.pose_mean) / self.pose_std

    def destandardise(self, x: Tensor) -> Tensor:
        return x * self.pose_std + self.pose_mean

    def encode(self, cloud: Tensor) -> Tensor:
        """[B, N, 6] (normalised xyz + normals) -> [B, embed_dim]."""
        if not self.config.use_normals:
            cloud = cloud[..., :3]
        return self.encoder(cloud)

    def eps(self, x_t: Tensor, t: Tensor, emb: Tensor) -> Tensor:
        """Predicted noise [B, 62] of standardised noisy poses x_t [B, 62] at steps t [B]."""
        c = self.time_mlp(timestep_embedding(t, self.config.time_dim)) + self.obj_proj(emb)
        h = self.inp(x_t)
        for block in self.blocks:
            h = block(h, c)
        return self.out(self.out_norm(h))

    def loss(self, x0: Tensor, emb: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """Epsilon-prediction MSE on standardised poses x0 [B, 62]."""
        abar = self.alphas_cumprod[t].unsqueeze(-1)
        x_t = abar.sqrt() * x0 + (1 - abar).sqrt() * noise
        return torch.nn.functional.mse_loss(self.eps(x_t, t, emb), noise)

    # --- sampling ----------------------------------------------------------------------
    def respaced(self, steps: int | None) -> tuple[list[int], Tensor]:
        """(model timesteps, ascending; their cumulative alphas, float64) for ``steps``."""
        total = self.config.timesteps
        if steps is None or steps >= total:
            ts = list(range(total))
        else:
            if steps < 1:
                raise ValueError(f"sampling steps must be >= 1, got {steps}")
            ts = sorted({int(round(x)) for x in np.linspace(0, total - 1, steps)})
        return ts, self._abar64[ts]

    @torch.no_grad()
    def sample_standardised(self, emb: Tensor, n: int, generator: torch.Generator,
                            steps: int | None = None) -> Tensor:  # fmt: skip
        """Ancestral sampling of n standardised poses [n, 62] for one embedding [1, E]."""
        ts, abar = self.respaced(steps)
        abar_prev = torch.cat([torch.ones(1, dtype=torch.float64), abar[:-1]])
        beta = 1 - abar / abar_prev
        var = beta * (1 - abar_prev) / (1 - abar)
        emb = emb.expand(n, -1)
        x = torch.randn(n, POSE_DIM, generator=generator)
        clip = self.config.clip_denoised
        for i in reversed(range(len(ts))):
            t = torch.full((n,), ts[i], dtype=torch.long)
            e = self.eps(x, t, emb).double()
            x0 = (x.double() - (1 - abar[i]).sqrt() * e) / abar[i].sqrt()
            if clip > 0:
                x0 = x0.clamp(-clip, clip)
            mean = (abar_prev[i].sqrt() * beta[i] / (1 - abar[i])) * x0 + (
                (1 - beta[i]).sqrt() * (1 - abar_prev[i]) / (1 - abar[i])) * x.double()
            if i > 0:
                z = torch.randn(n, POSE_DIM, generator=generator, dtype=torch.float64)
                x = (mean + var[i].sqrt() * z).float()
            else:
                x = mean.float()
        return x


# ----------------------------------------------------------------------------- sampling API


@torch.no_grad()
def sample_grasps(model: GraspDiffusion, asset, n: int, seed: int = 0, steps: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """``n`` bimanual grasps for ``asset`` in its object frame: wrist_pos [n,2,3] (m),
    wrist_rot [n,2,3,3] (rotations, det +1), joints [n,2,22] (within limits), hands (right,
    left). Deterministic for a given model, asset, seed and ``steps`` (None: all timesteps)."""
    if n <= 0:
        raise ValueError(f"number of samples must be positive, got {n}")
    was_training = model.training
    model.eval()
    try:
        com, scale = object_frame(asset)
        cloud = object_cloud(asset.points, asset.normals, com, scale, model.config.object_points)
        emb = model.encode(cloud[None])
        gen = torch.Generator().manual_seed(int(seed))
        x = model.sample_standardised(emb, n, gen, steps)
        poses = model.destandardise(x).numpy()
    finally:
        model.train(was_training)
    return split_pose_vector(poses, com, scale)


# ----------------------------------------------------------------------------- checkpoints


def save_ddpm(path: str | os.PathLike, model: GraspDiffusion, extra: dict | None = None) -> Path:
    """Write the model, its config and stats (+ ``extra``: plain values/tensors) atomically."""
    path = Path(path)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(model.config.to_dict(), sort_keys=True),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "stats": {k: torch.from_numpy(v) for k, v in model.stats().items()},
        "extra": dict(extra or {}),
    }
    return atomic_torch_save(payload, path)


def read_ddpm_checkpoint(path: str | os.PathLike) -> dict:
    """The raw payload, with format, version and entries checked (CheckpointError)."""
    path = Path(path)
    payload = load_torch_payload(path, "DDPM checkpoint")
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"DDPM checkpoint {path}: not a {FORMAT} checkpoint "
                              f"(format {found!r})")  # fmt: skip
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"DDPM checkpoint {path}: format version "
                              f"{payload.get('format_version')!r}, this code reads "
                              f"{FORMAT_VERSION}")  # fmt: skip
    for key in ("config", "state_dict", "stats", "extra"):
        if key not in payload:
            raise CheckpointError(f"DDPM checkpoint {path}: missing entry {key!r}")
    return payload


def load_ddpm(path: str | os.PathLike) -> tuple[GraspDiffusion, DDPMConfig, dict]:
    """(model in eval mode, config, stats {"mean", "std"} [62] numpy) or CheckpointError."""
    path = Path(path)
    payload = read_ddpm_checkpoint(path)
    try:
        raw = payload["config"]
        config = DDPMConfig.from_dict(json.loads(raw) if isinstance(raw, str) else raw)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"DDPM checkpoint {path}: invalid model config: {exc}") from exc
    model = GraspDiffusion(config)
    load_weights(model, payload["state_dict"], f"DDPM checkpoint {path}", "grasp prior")
    stats = payload["stats"]
    try:
        mean = torch.as_tensor(stats["mean"]).float().reshape(POSE_DIM)
        std = torch.as_tensor(stats["std"]).float().reshape(POSE_DIM)
    except (KeyError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"DDPM checkpoint {path}: normalisation stats are not two "
                              f"[{POSE_DIM}] vectors: {exc}") from exc  # fmt: skip
    if not (torch.isfinite(std).all() and (std > 0).all() and torch.isfinite(mean).all()):
        raise CheckpointError(f"DDPM checkpoint {path}: normalisation stats are not finite "
                              "or a std is not positive")  # fmt: skip
    if not (torch.equal(mean, model.pose_mean) and torch.equal(std, model.pose_std)):
        raise CheckpointError(f"DDPM checkpoint {path}: stored stats differ from the model's "
                              "pose_mean/pose_std buffers")  # fmt: skip
    return model, config, {"mean": mean.numpy(), "std": std.numpy()}


# ----------------------------------------------------------------------------- training


def _lr_at(step: int, total: int, cfg: DDPMTrainConfig) -> float:
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = min(1.0, (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
    lo = cfg.lr * cfg.min_lr_factor
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * t))


def _fps_views(dataset: Sequence[dict], config: DDPMConfig, views: int, seed: int) -> Tensor:
    """[O, V, object_points, 6]: view 0 from point 0 (as at inference), others seeded."""
    out = []
    for k, e in enumerate(dataset):
        rng = np.random.default_rng([seed, 23, k])
        n = len(e["points"])
        starts = [0] + [int(rng.integers(1, n)) if n > 1 else 0 for _ in range(views - 1)]
        out.append(torch.stack([object_cloud(e["points"], e["normals"], e["com"], e["scale"],
                                             config.object_points, s) for s in starts]))
    return torch.stack(out)


def _draw_batch(dataset: Sequence[dict], sizes: np.ndarray, cfg: DDPMTrainConfig,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(object index [B], grasp index within the object [B]) of one step."""
    if cfg.sampling == "object":
        pool = rng.choice(len(dataset), size=min(cfg.objects_per_step, len(dataset)),
                          replace=False)  # fmt: skip
        obj = pool[rng.integers(len(pool), size=cfg.batch)]
        grasp = np.floor(rng.random(cfg.batch) * sizes[obj]).astype(np.int64)
    else:
        flat = rng.integers(int(sizes.sum()), size=cfg.batch)
        ends = np.cumsum(sizes)
        obj = np.searchsorted(ends, flat, side="right")
        grasp = flat - (ends[obj] - sizes[obj])
    return obj, np.minimum(grasp, sizes[obj] - 1)


def train_ddpm(model: GraspDiffusion, dataset: Sequence[dict],
               config: DDPMTrainConfig = DDPMTrainConfig(), out_dir: str | Path = "out/ddpm",
               resume: bool = True, progress: bool = True, command: str | None = None,
               stop_after: int | None = None) -> dict:  # fmt: skip
    """Train ``model`` in place on ``dataset`` (``load_grasp_dataset`` entries).

    A fresh run sets the model's standardisation stats from the dataset; with ``resume`` and
    an existing ``out_dir/last.pt`` the weights (stats included), optimiser state and step are
    restored first; its model config and dataset fingerprint must equal this run's, else
    CheckpointError naming the file. ``stop_after``: run at most this many steps in this call.
    Returns step counts, the final loss, the history and timing."""
    cfg = config
    check_dataset(dataset)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    last = out_dir / LAST
    total = int(cfg.steps)
    fingerprint = dataset_fingerprint(dataset)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    state = TrainingState()
    if resume and last.exists():
        ck_model, ck_config, _ = load_ddpm(last)
        extra = read_ddpm_checkpoint(last)["extra"]
        if ck_config != model.config:
            raise CheckpointError(f"DDPM checkpoint {last}: model config differs from the "
                                  f"model being trained ({ck_config} vs {model.config}); "
                                  "train from scratch (--fresh) or use another --out")
        if extra.get("dataset") != fingerprint:
            raise CheckpointError(f"DDPM checkpoint {last}: trained on another dataset "
                                  "(objects or grasp counts differ); train from scratch "
                                  "(--fresh) or use another --out")  # fmt: skip
        model.load_state_dict(ck_model.state_dict())
        if "optimizer" in extra:
            try:
                opt.load_state_dict(extra["optimizer"])
            except (ValueError, KeyError) as exc:
                raise CheckpointError(f"DDPM checkpoint {last}: optimiser state does not "
                                      f"match the model: {exc}") from exc  # fmt: skip
        state = TrainingState(int(extra.get("step", 0)), float(extra.get("seconds", 0.0)),
                              list(extra.get("history", [])))  # fmt: skip
    else:
        stats = pose_stats(dataset, model.config.min_std)
        model.set_stats(stats["mean"], stats["std"])
        (out_dir / LOG).unlink(missing_ok=True)
    start_step = state.step
    state.saved_step = state.step if last.exists() and resume else -1

    def save() -> None:
        save_ddpm(last, model, {
            "kind": "train_state", "step": state.step, "total_steps": total,
            "train_config": asdict(cfg), "optimizer": opt.state_dict(),
            "history": state.history, "dataset": fingerprint, "command": command,
            "seconds": state.elapsed_s,
        })  # fmt: skip

    sizes = np.array([len(e["poses"]) for e in dataset], dtype=np.int64)
    poses = [torch.as_tensor(np.asarray(e["poses"], dtype=np.float32)) for e in dataset]
    views = _fps_views(dataset, model.config, cfg.fps_views, cfg.seed)
    n_timesteps = model.config.timesteps

    def loss_at(step: int) -> tuple[torch.Tensor, dict[str, float]]:
        rng = np.random.default_rng([cfg.seed, 13, step])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        torch.manual_seed(int(rng.integers(2**62)))  # dropout
        obj, grasp = _draw_batch(dataset, sizes, cfg, rng)
        uniq, inverse = np.unique(obj, return_inverse=True)
        view = rng.integers(cfg.fps_views, size=len(uniq))
        cloud = views[torch.as_tensor(uniq), torch.as_tensor(view)]
        x0 = torch.stack([poses[o][g] for o, g in zip(obj, grasp, strict=True)])
        t = torch.as_tensor(rng.integers(n_timesteps, size=cfg.batch))
        noise = torch.randn(cfg.batch, POSE_DIM, generator=gen)
        emb = model.encode(cloud)[torch.as_tensor(inverse)]
        return model.loss(model.standardise(x0), emb, t, noise), {}

    run_s = run_training(model, opt, state, total_steps=total,
                         lr_at=lambda k: _lr_at(k, total, cfg), loss_at=loss_at, save=save,
                         checkpoint=last, log_path=out_dir / LOG, log_every=cfg.log_every,
                         checkpoint_every=cfg.checkpoint_every, grad_clip=cfg.grad_clip,
                         stop_after=stop_after, progress=progress,
                         desc="train ddpm")  # fmt: skip
    model.eval()
    return {
        "step": state.step, "start_step": start_step, "total_steps": total,
        "loss": state.history[-1]["loss"] if state.history else math.nan,
        "history": state.history, "checkpoint": str(last), "seconds": state.elapsed_s,
        "seconds_this_run": run_s,
        "step_s": (state.elapsed_s / state.step) if state.step else math.nan,
        "run_steps": state.step - start_step,
        "num_objects": len(dataset), "num_grasps": int(sizes.sum()),
    }  # fmt: skip
