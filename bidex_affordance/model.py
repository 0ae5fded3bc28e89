"""Collaborative affordance model (paper section II-C): PointNet++ SSG + first/second heads.

Architecture (pure torch, channels-last tensors ``[B, N, C]``):

* **Per-object normalisation.** ``encode`` takes surface points in metres and maps each cloud
  into a canonical frame: subtract the point centroid (mean of the points), divide by the
  bounding-box half-diagonal ``0.5 * |max - min|``. Our objects (0.2-0.7 m) then span about
  [-1, 1] whatever their size, so the set-abstraction radii below are in these units (the
  label Gaussians, sigma = 5% of the bbox diagonal, have sigma = 0.1 in this frame). The
  conditioning features phi of the second head are computed in the same frame.
* **Backbone.** PointNet++ single-scale grouping: SA1 (512 centroids, r = 0.2, 32 samples),
  SA2 (128 centroids, r = 0.4, 32 samples), SA3 (group-all, global feature), then three
  feature-propagation layers (inverse-distance 3-NN interpolation + skip features + shared MLP)
  back to all N points. Level-0 point features are the normalised xyz and the normals.
  Farthest point sampling runs per cloud on CPU numpy through ``fpsample`` (QuickFPS); if the
  package is missing a torch loop is used. It is not differentiable (it only picks indices).
  Training starts FPS at a random point, eval mode at point 0 (deterministic).
* **Density-invariant ball query.** The model trains on ``train_points`` (2048) random
  surface points but infers on 8192. A ball query that takes the *nearest* k points would see
  a 2x smaller neighbourhood at 4x density, so instead the k points kept inside the ball are
  a uniform random subset (the CUDA reference takes the first k in index order, which is only
  random if the points are). The subset comes from a random priority per point: fresh in
  training, a fixed seeded one in eval mode (so inference is deterministic). Grouped relative
  coordinates are divided by the radius.
* **Heads.** ``first``: sigma(g_first(f_i)). ``second`` (sequential mode):
  sigma(g_second([f_i; phi(x_i, x_first)])) with phi = (x_i - x_first, d_i = |x_i - x_first|,
  d_i / max_j d_j) in the normalised frame; the last term (``phi_relative_distance``) tells a
  per-point head how far x_i is relative to the farthest point from the first hand (opposite
  sides are a strong cue for a second hand). ``second_first_feature`` (also feed f at the
  first keypoint) and ``second_context`` (a max-pooled summary of [f_i; phi_i]) are optional,
  off by default. ``joint`` mode is the paper's ablation: one head predicts both maps from f_i
  alone (``joint_logits -> [B, N, 2]``), with no conditioning on the first keypoint; in that
  mode ``second_logits`` ignores ``first_xyz``.
* **Fourier features.** The label Gaussians are narrow (sigma = 0.1 here) and often sit at
  extremal points, where raw coordinates change little; MLPs on raw xyz learn such sharp maps
  slowly. The level-0 skip features of the last propagation layer and phi are therefore
  extended with sin/cos(2^k pi v), k < ``fourier_octaves`` (6). On the synthetic test task
  this lifted held-out AP after 150 steps from ~0.75/0.6 (first/second) to ~0.82/0.8.
* Normalisation layers are per-point LayerNorm by default (no batch statistics: identical
  behaviour in train and eval, for any batch size or number of points).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bidex_affordance.defaults import DEFAULT_TEMPERATURE  # re-exported: model.DEFAULT_TEMPERATURE

try:  # QuickFPS on CPU numpy; the torch loop below is the fallback
    import fpsample as _fpsample
except ImportError:  # pragma: no cover - fpsample is a project dependency
    _fpsample = None

MODES = ("sequential", "joint")
NORMS = ("layer", "batch", "none")
PHI_BASE = 4  # relative position (3) + distance (1)
SECOND_HEAD_CHUNK = 2  # conditionings per pass of the second head at inference (2: its
# intermediates stay in cache; 0.8 s for 64 x 8192 against 2.2 s in one pass, this machine)
_EVAL_PRIORITY_SEED = 1234  # fixed ball-query priorities in eval mode




@dataclass(frozen=True)
class AffordanceConfig:
    """Model hyper-parameters. All lengths are in the normalised object frame (see module doc)."""

    mode: str = "sequential"  # "sequential" (paper) or "joint" (ablation)
    train_points: int = 2048  # points per cloud in training (inference uses all, e.g. 8192)
    sa_npoints: tuple[int, ...] = (512, 128)  # centroids of SA1, SA2 (then group-all)
    sa_radii: tuple[float, ...] = (0.2, 0.4)
    sa_nsamples: tuple[int, ...] = (32, 32)  # 64 in SA2 doubles the train step on CPU
    sa_mlps: tuple[tuple[int, ...], ...] = ((64, 64, 128), (128, 128, 256))
    global_mlp: tuple[int, ...] = (256, 512, 512)  # SA3 group-all
    # feature propagation, coarse -> fine; the last layer's MLP ends with feature_dim channels
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 128), (128,))
    feature_dim: int = 128  # C of the per-point features f_i
    head_hidden: int = 128
    second_head_layers: int = 2  # hidden layers of g_second (it has to reason about phi)
    second_first_feature: bool = False  # also feed f_first (the feature at the first keypoint)
    second_context: int = 0  # >0: width of a max-pooled context of [f_i; phi_i] fed back in
    phi_relative_distance: bool = True  # phi also gets |x_i - x_first| / max_j |x_j - x_first|
    fourier_octaves: int = 6  # sin/cos(2^k pi v), k < octaves, of level-0 xyz and of phi (0: off)
    dropout: float = 0.1
    norm: str = "layer"  # "layer" (per point), "batch", "none"
    use_normals: bool = True

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        n = len(self.sa_npoints)
        if not (len(self.sa_radii) == len(self.sa_nsamples) == len(self.sa_mlps) == n):
            raise ValueError("sa_npoints, sa_radii, sa_nsamples and sa_mlps need equal lengths")
        if len(self.fp_mlps) != n + 1:
            raise ValueError(f"fp_mlps needs {n + 1} entries (one per SA level incl. global)")
        if self.train_points < 1 or min(self.sa_npoints) < 1 or min(self.sa_nsamples) < 1:
            raise ValueError("train_points, sa_npoints and sa_nsamples must be positive")
        if self.feature_dim < 1 or any(len(m) == 0 for m in self.fp_mlps[:-1]):
            raise ValueError("feature_dim must be positive and fp_mlps[:-1] non-empty")
        if not self.global_mlp or any(len(m) == 0 for m in self.sa_mlps):
            raise ValueError("global_mlp and every sa_mlps entry need at least one layer")
        if min(self.sa_radii) <= 0:
            raise ValueError("sa_radii must be positive")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("dropout must be in [0, 1)")

    def fp_widths(self, i: int) -> tuple[int, ...]:
        """MLP widths of feature-propagation layer i (the last one ends with feature_dim)."""
        w = tuple(self.fp_mlps[i])
        return w + (self.feature_dim,) if i == len(self.fp_mlps) - 1 else w

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> AffordanceConfig:
        """Inverse of ``to_dict`` (lists from JSON become tuples); unknown keys raise."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown AffordanceConfig keys: {sorted(unknown)}")

        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, list | tuple) else v

        return cls(**{k: tup(v) for k, v in d.items()})


# ----------------------------------------------------------------------------- geometry ops


def normalize_cloud(points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """[B, N, 3] metres -> (normalised points, centre [B,1,3], scale [B,1,1]).

    centre = mean of the points, scale = bounding-box half-diagonal (clamped at 1e-6).
    """
    center = points.mean(dim=1, keepdim=True)
    extent = points.amax(dim=1, keepdim=True) - points.amin(dim=1, keepdim=True)
    scale = (0.5 * extent.norm(dim=-1, keepdim=True)).clamp_min(1e-6)
    return (points - center) / scale, center, scale


def fourier_features(x: Tensor, octaves: int) -> Tensor:
    """[..., D] -> [..., 2 * octaves * D]: sin and cos of 2^k pi x for k < octaves."""
    if octaves <= 0:
        return x[..., :0]
    freq = math.pi * 2.0 ** torch.arange(octaves, dtype=x.dtype, device=x.device)
    ang = (x.unsqueeze(-1) * freq).flatten(-2)
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


def _fps_torch(xyz: Tensor, npoint: int, start: int) -> Tensor:
    """Plain farthest point sampling of one cloud [N, 3] -> [npoint] (fallback, O(N npoint))."""
    n = xyz.shape[0]
    idx = torch.empty(npoint, dtype=torch.long)
    dist = torch.full((n,), float("inf"), dtype=xyz.dtype)
    cur = start
    for i in range(npoint):
        idx[i] = cur
        dist = torch.minimum(dist, ((xyz - xyz[cur]) ** 2).sum(-1))
        cur = int(dist.argmax())
    return idx


def farthest_point_sample(xyz: Tensor, npoint: int, random_start: bool = False) -> Tensor:
    """FPS per cloud: [B, N, 3] -> LongTensor [B, npoint] of distinct indices.

    Uses ``fpsample.bucket_fps_kdline_sampling`` on CPU numpy (not differentiable). The start
    point is index 0, or a random one (torch RNG) when ``random_start``. If npoint >= N all
    indices are returned in order.
    """
    b, n, _ = xyz.shape
    if npoint >= n:
        return torch.arange(n, device=xyz.device).expand(b, n).clone()
    out = []
    pts = xyz.detach().to("cpu", torch.float32)
    for k in range(b):
        start = int(torch.randint(n, (1,))) if random_start else 0
        if _fpsample is not None:
            h = 3 if n <= 256 else 5 if n <= 2048 else 7
            ids = _fpsample.bucket_fps_kdline_sampling(pts[k].numpy(), npoint, h=h,
                                                       start_idx=start)
            out.append(torch.from_numpy(np.asarray(ids, dtype=np.int64)))
        else:  # pragma: no cover
            out.append(_fps_torch(pts[k], npoint, start))
    return torch.stack(out).to(xyz.device)


def gather_points(x: Tensor, idx: Tensor) -> Tensor:
    """x [B, N, C], idx [B, ...] -> [B, ..., C]."""
    b = x.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(x, 1, flat.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def ball_query(radius: float, nsample: int, xyz: Tensor, new_xyz: Tensor,
               priority: Tensor | None = None) -> Tensor:
    """Indices of up to ``nsample`` points of ``xyz`` [B,N,3] within ``radius`` of each
    ``new_xyz`` [B,M,3] centre -> LongTensor [B, M, nsample].

    Among the points inside the ball (squared distance <= radius^2) those with the lowest
    ``priority`` ([B, N] or [N]; default: index order, as the CUDA reference) are kept, in
    increasing priority. Balls with fewer than ``nsample`` points are padded with their first
    index; a ball with no point at all (a centre far from the cloud) gets the nearest point.
    """
    b, n, _ = xyz.shape
    d2 = torch.cdist(new_xyz, xyz).square()  # [B, M, N]
    if priority is None:
        priority = torch.arange(n, device=xyz.device, dtype=xyz.dtype)
    key = priority.to(xyz.dtype).expand(b, 1, n) if priority.dim() == 1 else priority[:, None]
    key = torch.where(d2 <= radius * radius, key, torch.full_like(d2, float("inf")))
    k = min(nsample, n)
    vals, idx = key.topk(k, dim=-1, largest=False)  # sorted ascending
    valid = torch.isfinite(vals)
    nearest = d2.argmin(dim=-1, keepdim=True)
    first = torch.where(valid[..., :1], idx[..., :1], nearest)
    idx = torch.where(valid, idx, first)
    if k < nsample:
        idx = torch.cat([idx, first.expand(*first.shape[:-1], nsample - k)], dim=-1)
    return idx


def three_nn_interpolate(xyz: Tensor, known_xyz: Tensor, known_feat: Tensor) -> Tensor:
    """Inverse-distance interpolation from the 3 nearest known points: -> [B, N, C]."""
    m = known_xyz.shape[1]
    if m == 1:
        return known_feat.expand(-1, xyz.shape[1], -1)
    k = min(3, m)
    d2 = torch.cdist(xyz, known_xyz).square()
    dk, ik = d2.topk(k, dim=-1, largest=False)
    w = 1.0 / (dk.clamp_min(0).sqrt() + 1e-8)
    w = w / w.sum(dim=-1, keepdim=True)
    return (gather_points(known_feat, ik) * w.unsqueeze(-1)).sum(dim=-2)


# ----------------------------------------------------------------------------- layers


class SharedMLP(nn.Module):
    """Linear -> norm -> ReLU per point on the last dimension (channels-last)."""

    def __init__(self, c_in: int, widths: Sequence[int], norm: str):
        super().__init__()
        self.linears = nn.ModuleList()
        self.norms = nn.ModuleList()
        self.norm = norm
        for w in widths:
            self.linears.append(nn.Linear(c_in, w, bias=norm == "none"))
            if norm == "layer":
                self.norms.append(nn.LayerNorm(w))
            elif norm == "batch":
                self.norms.append(nn.BatchNorm1d(w))
            else:
                self.norms.append(nn.Identity())
            c_in = w
        self.c_out = c_in

    def forward(self, x: Tensor) -> Tensor:
        for lin, nrm in zip(self.linears, self.norms, strict=True):
            x = lin(x)
            if self.norm == "batch":
                shape = x.shape
                x = nrm(x.reshape(-1, shape[-1])).reshape(shape)
            else:
                x = nrm(x)
            x = torch.relu(x)
        return x


class SetAbstraction(nn.Module):
    """FPS centroids + ball query + shared MLP on [relative xyz / r; features] + max-pool."""

    def __init__(self, npoint: int, radius: float, nsample: int, c_in: int,
                 widths: Sequence[int], norm: str):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp = SharedMLP(c_in + 3, widths, norm)

    def forward(self, xyz: Tensor, feat: Tensor | None) -> tuple[Tensor, Tensor]:
        b, n, _ = xyz.shape
        cidx = farthest_point_sample(xyz, self.npoint, random_start=self.training)
        new_xyz = gather_points(xyz, cidx)
        if self.training:
            priority = torch.rand(b, n, device=xyz.device)
        else:
            g = torch.Generator().manual_seed(_EVAL_PRIORITY_SEED)
            priority = torch.rand(n, generator=g).to(xyz.device)
        gidx = ball_query(self.radius, self.nsample, xyz, new_xyz, priority)  # [B, M, S]
        rel = (gather_points(xyz, gidx) - new_xyz.unsqueeze(2)) / self.radius
        grouped = rel if feat is None else torch.cat([rel, gather_points(feat, gidx)], dim=-1)
        return new_xyz, self.mlp(grouped).amax(dim=2)


class GlobalAbstraction(nn.Module):
    """Group-all set abstraction: MLP on [xyz; features] of all points, max-pooled."""

    def __init__(self, c_in: int, widths: Sequence[int], norm: str):
        super().__init__()
        self.mlp = SharedMLP(c_in + 3, widths, norm)

    def forward(self, xyz: Tensor, feat: Tensor) -> tuple[Tensor, Tensor]:
        g = self.mlp(torch.cat([xyz, feat], dim=-1)).amax(dim=1, keepdim=True)
        return xyz.new_zeros(xyz.shape[0], 1, 3), g


class FeaturePropagation(nn.Module):
    def __init__(self, c_in: int, widths: Sequence[int], norm: str):
        super().__init__()
        self.mlp = SharedMLP(c_in, widths, norm)

    def forward(self, xyz: Tensor, known_xyz: Tensor, skip: Tensor | None,
                known_feat: Tensor) -> Tensor:
        x = three_nn_interpolate(xyz, known_xyz, known_feat)
        if skip is not None:
            x = torch.cat([x, skip], dim=-1)
        return self.mlp(x)


def _head(c_in: int, hidden: int, layers: int, c_out: int, dropout: float) -> nn.Sequential:
    mods: list[nn.Module] = []
    for _ in range(layers):
        mods += [nn.Linear(c_in, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Dropout(dropout)]
        c_in = hidden
    mods.append(nn.Linear(c_in, c_out))
    return nn.Sequential(*mods)


# ----------------------------------------------------------------------------- model


class AffordanceNet(nn.Module):
    """PointNet++ SSG backbone with a first-hand head and a conditional second-hand head."""

    def __init__(self, config: AffordanceConfig | None = None):
        super().__init__()
        self.config = cfg = config or AffordanceConfig()
        c0 = 3 if cfg.use_normals else 0  # level-0 features for SA1 (normals)
        self.sa = nn.ModuleList()
        c = c0
        for npnt, r, ns, widths in zip(cfg.sa_npoints, cfg.sa_radii, cfg.sa_nsamples,
                                       cfg.sa_mlps, strict=True):
            self.sa.append(SetAbstraction(npnt, r, ns, c, widths, cfg.norm))
            c = widths[-1]
        self.global_sa = GlobalAbstraction(c, cfg.global_mlp, cfg.norm)
        # FP layers, coarse -> fine: interpolate level l+1 onto level l, skip = level l features
        c_xyz = 3 * (1 + 2 * cfg.fourier_octaves)  # level-0 xyz (+ its Fourier features)
        skip_chans = [c_xyz + c0] + [m[-1] for m in cfg.sa_mlps]  # level 0: xyz (+ normals)
        self.fp = nn.ModuleList()
        c = cfg.global_mlp[-1]
        for i in range(len(cfg.fp_mlps)):
            widths = cfg.fp_widths(i)
            level = len(cfg.sa_mlps) - i  # skip level
            self.fp.append(FeaturePropagation(c + skip_chans[level], widths, cfg.norm))
            c = widths[-1]
        fd = cfg.feature_dim
        if cfg.mode == "sequential":
            self.head_first = _head(fd, cfg.head_hidden, 1, 1, cfg.dropout)
            c_in = fd + self.phi_dim + (fd if cfg.second_first_feature else 0)
            if cfg.second_context > 0:
                self.second_ctx = SharedMLP(c_in, (cfg.second_context, cfg.second_context),
                                            "layer")
                c_in += cfg.second_context
            self.head_second = _head(c_in, cfg.head_hidden, cfg.second_head_layers, 1,
                                     cfg.dropout)
        else:
            self.head_joint = _head(fd, cfg.head_hidden, cfg.second_head_layers, 2, cfg.dropout)

    # ---------------------------------------------------------------- backbone
    def encode(self, points: Tensor, normals: Tensor) -> Tensor:
        """Per-point features f_i: points/normals [B, N, 3] (metres) -> [B, N, C]."""
        if points.dim() != 3 or points.shape[-1] != 3 or normals.shape != points.shape:
            raise ValueError(f"points and normals must both be [B, N, 3], got "
                             f"{tuple(points.shape)} and {tuple(normals.shape)}")
        xyz, _, _ = normalize_cloud(points)
        feat0 = normals if self.config.use_normals else None
        xyzs, feats = [xyz], [feat0]
        for sa in self.sa:
            nx, nf = sa(xyzs[-1], feats[-1])
            xyzs.append(nx)
            feats.append(nf)
        gx, gf = self.global_sa(xyzs[-1], feats[-1])
        known_xyz, known_feat = gx, gf
        nlev = len(self.sa)
        for i, fp in enumerate(self.fp):
            level = nlev - i
            skip = feats[level]
            if level == 0:
                skip = torch.cat([xyz, fourier_features(xyz, self.config.fourier_octaves)]
                                 + ([] if feat0 is None else [feat0]), dim=-1)
            known_feat = fp(xyzs[level], known_xyz, skip, known_feat)
            known_xyz = xyzs[level]
        return known_feat

    # ---------------------------------------------------------------- heads
    def joint_logits(self, features: Tensor) -> Tensor:
        """Joint ablation: both maps from f_i alone -> [B, N, 2] (first, second)."""
        if self.config.mode != "joint":
            raise RuntimeError("joint_logits is only available in mode='joint'")
        return self.head_joint(features)

    def first_logits(self, features: Tensor) -> Tensor:
        if self.config.mode == "joint":
            return self.joint_logits(features)[..., 0]
        return self.head_first(features).squeeze(-1)

    def first_heatmap(self, features: Tensor) -> Tensor:
        return torch.sigmoid(self.first_logits(features))

    @property
    def phi_dim(self) -> int:
        base = PHI_BASE + int(self.config.phi_relative_distance)
        return base * (1 + 2 * self.config.fourier_octaves)

    def phi(self, points: Tensor, first_xyz: Tensor) -> Tensor:
        """phi(x_i, x_first) [B, N, ``phi_dim``]: x_i - x_first and its length d_i in the
        normalised frame, and (``phi_relative_distance``) d_i / max_j d_j: 4 or 5 channels,
        each extended with its ``fourier_octaves`` sin/cos features (65 by default)."""
        _, _, scale = normalize_cloud(points)
        rel = (points - first_xyz.unsqueeze(1)) / scale
        d = rel.norm(dim=-1, keepdim=True)
        parts = [rel, d]
        if self.config.phi_relative_distance:
            parts.append(d / d.amax(dim=1, keepdim=True).clamp_min(1e-6))
        phi = torch.cat(parts, dim=-1)
        return torch.cat([phi, fourier_features(phi, self.config.fourier_octaves)], dim=-1)

    def second_logits(self, features: Tensor, points: Tensor, first_xyz: Tensor) -> Tensor:
        """Second-hand logits [B, N] given the first keypoint ``first_xyz`` [B, 3] (metres).

        In joint mode the prediction does not depend on ``first_xyz`` (it is ignored)."""
        if self.config.mode == "joint":
            return self.joint_logits(features)[..., 1]
        if first_xyz.shape != (points.shape[0], 3):
            raise ValueError(f"first_xyz must be [B, 3], got {tuple(first_xyz.shape)}")
        parts = [features, self.phi(points, first_xyz)]
        if self.config.second_first_feature:
            near = (points - first_xyz.unsqueeze(1)).square().sum(-1).argmin(dim=1)  # [B]
            f_first = gather_points(features, near[:, None])  # [B, 1, C]
            parts.append(f_first.expand(-1, features.shape[1], -1))
        x = torch.cat(parts, dim=-1)
        if self.config.second_context > 0:
            ctx = self.second_ctx(x).amax(dim=1, keepdim=True)
            x = torch.cat([x, ctx.expand(-1, x.shape[1], -1)], dim=-1)
        return self.head_second(x).squeeze(-1)

    def second_heatmap(self, features: Tensor, points: Tensor, first_xyz: Tensor) -> Tensor:
        return torch.sigmoid(self.second_logits(features, points, first_xyz))

    def second_heatmaps_one_cloud(self, features: Tensor, points: Tensor,
                                  first_xyz: Tensor) -> Tensor:  # fmt: skip
        """:meth:`second_heatmap` of one cloud under ``n`` conditionings, [n, N]: ``features``
        [1, N, C] and ``points`` [1, N, 3] are one cloud's, ``first_xyz`` [n, 3]; eval only.

        The same numbers as ``second_heatmap(features.expand(n, ...), ...)``, cheaper: the
        head's first layer is linear in its input [f_i, phi(x_i, x_first)], so its part on the
        features, which all n conditionings share, is computed once instead of n times, and
        the rest runs ``SECOND_HEAD_CHUNK`` conditionings at a time, so that no [n, N, C]
        input is ever built (a grasp request's 64 pairs on 8192 points: 400 MB)."""
        cfg = self.config
        first_layer = self.head_second[0] if cfg.mode == "sequential" else None
        if (self.training or cfg.second_first_feature or cfg.second_context > 0
                or not isinstance(first_layer, nn.Linear)):
            n = first_xyz.shape[0]
            return self.second_heatmap(features.expand(n, -1, -1), points.expand(n, -1, -1),
                                       first_xyz)  # fmt: skip
        c = features.shape[-1]
        shared = F.linear(features[0], first_layer.weight[:, :c], first_layer.bias)  # [N, H]
        w_phi = first_layer.weight[:, c:]
        rest = self.head_second[1:]
        out = []
        for start in range(0, first_xyz.shape[0], SECOND_HEAD_CHUNK):
            xyz = first_xyz[start:start + SECOND_HEAD_CHUNK]
            phi = self.phi(points.expand(len(xyz), -1, -1), xyz)  # [b, N, phi_dim]
            out.append(torch.sigmoid(rest(shared + F.linear(phi, w_phi)).squeeze(-1)))
        return torch.cat(out)

    # ---------------------------------------------------------------- inference
    @torch.no_grad()
    def predict(self, points: np.ndarray, normals: np.ndarray, selection: str = "argmax",
                temperature: float = DEFAULT_TEMPERATURE, generator: torch.Generator | None = None,
                first_index: int | None = None) -> dict:
        """Heatmaps and keypoints for one cloud (e.g. 8192 points), eval mode, no grad.

        Returns ``first_heatmap`` [N], ``first_index``, ``second_heatmap`` [N] (conditioned on
        the selected first keypoint, or on ``first_index`` when given), ``second_index``, the
        keypoints' coordinates ``first_point``/``second_point`` and ``seconds`` (wall time).
        """
        out = self.predict_pairs(points, normals, 1, selection, temperature, generator,
                                 first_index)  # fmt: skip
        return {
            "first_heatmap": out["first_heatmap"], "first_index": int(out["first_indices"][0]),
            "second_heatmap": out["second_heatmap"], "second_index": int(out["second_indices"][0]),
            "first_point": out["first_points"][0], "second_point": out["second_points"][0],
            "seconds": out["seconds"],
        }  # fmt: skip

    @torch.no_grad()
    def predict_pairs(self, points: np.ndarray, normals: np.ndarray, n: int,
                      selection: str = "sample", temperature: float = DEFAULT_TEMPERATURE,
                      generator: torch.Generator | None = None,
                      first_index: int | None = None) -> dict:  # fmt: skip
        """``n`` keypoint pairs for one cloud: ``n`` first keypoints selected from the first map
        (``sample`` draws them independently, so they differ; ``argmax`` repeats one), then
        each one's conditional second map (one batched pass over the ``n`` conditionings) and
        its keypoint. The cloud is encoded once.

        Returns ``first_heatmap`` [N], ``first_indices`` / ``second_indices`` [n],
        ``first_points`` / ``second_points`` [n, 3], ``second_heatmap`` [N] (of pair 0) and
        ``seconds``. In the joint ablation the second map ignores the conditioning.
        """
        t0 = time.perf_counter()
        if int(n) < 1:
            raise ValueError(f"number of keypoint pairs must be positive, got {n}")
        n = int(n)
        pts, nrm = validate_cloud(points, normals)
        if first_index is not None and not 0 <= int(first_index) < len(pts):
            raise ValueError(f"first_index {first_index} out of range for {len(pts)} points")
        was_training = self.training
        self.eval()
        try:
            p = torch.from_numpy(pts)[None]
            f = self.encode(p, torch.from_numpy(nrm)[None])
            h1 = self.first_heatmap(f)[0]
            if first_index is not None:
                i1 = torch.full((n,), int(first_index), dtype=torch.long)
            else:
                i1 = select_keypoint(h1.expand(n, -1), selection, temperature, generator)
            h2 = self.second_heatmaps_one_cloud(f, p, p[0, i1])
            i2 = select_keypoint(h2, selection, temperature, generator)
        finally:
            self.train(was_training)
        i1, i2 = i1.numpy(), i2.numpy()
        return {
            "first_heatmap": h1.numpy(), "second_heatmap": h2[0].numpy(),
            "first_indices": i1, "second_indices": i2,
            "first_points": pts[i1].copy(), "second_points": pts[i2].copy(),
            "seconds": time.perf_counter() - t0,
        }  # fmt: skip


def validate_cloud(points, normals) -> tuple[np.ndarray, np.ndarray]:
    """Check one cloud for ``predict``: float32 copies of points/normals [N, 3], or ValueError."""
    out = []
    for name, a in (("points", points), ("normals", normals)):
        try:
            arr = np.asarray(a, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be a numeric [N, 3] array: {exc}") from exc
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"{name} must have shape [N, 3], got {arr.shape}")
        if arr.shape[0] == 0:
            raise ValueError(f"{name} is empty (0 points)")
        if not np.isfinite(arr).all():
            bad = int((~np.isfinite(arr)).any(axis=1).sum())
            raise ValueError(f"{name} contains NaN or inf values ({bad} rows)")
        out.append(np.ascontiguousarray(arr))
    if out[0].shape != out[1].shape:
        raise ValueError(f"points {out[0].shape} and normals {out[1].shape} differ in shape")
    return out[0], out[1]


def select_keypoint(heatmap: Tensor, mode: str = "argmax",
                    temperature: float = DEFAULT_TEMPERATURE,
                    generator: torch.Generator | None = None):
    """Pick a keypoint index from a heatmap [N] (-> int) or [B, N] (-> LongTensor [B]).

    ``argmax``: the highest score (deterministic). ``sample``: draw from
    softmax(heatmap / temperature) for diversity (reproducible with a seeded ``generator``).
    """
    h = torch.as_tensor(heatmap)
    if h.dim() not in (1, 2) or h.shape[-1] == 0:
        raise ValueError(f"heatmap must be [N] or [B, N] with N > 0, got {tuple(h.shape)}")
    h2 = h.reshape(-1, h.shape[-1]).float()
    if mode == "argmax":
        idx = h2.argmax(dim=-1)
    elif mode == "sample":
        if not (temperature > 0 and math.isfinite(temperature)):
            raise ValueError(f"temperature must be positive, got {temperature}")
        probs = torch.softmax(h2 / temperature, dim=-1)
        idx = torch.multinomial(probs, 1, generator=generator).squeeze(-1)
    else:
        raise ValueError(f"selection mode must be 'argmax' or 'sample', got {mode!r}")
    return int(idx[0]) if h.dim() == 1 else idx


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
