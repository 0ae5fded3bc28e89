"""A learned, differentiable reachability field of each arm over palm poses.

The IK filter (:class:`bidex_arm_ik.reachability.ReachabilityChecker`) says after synthesis
whether a grasp can be executed; inside the grasp optimiser that verdict is needed for
hundreds of candidates at every step, with a gradient. This module learns it once per arm
model: palm poses in the robot ``base`` frame are drawn over the region around the table where
grasps happen, each is judged by the checker's single-arm part
(:meth:`~bidex_arm_ik.reachability.ReachabilityChecker.check_arm`: workspace, Pinocchio IK of
pre-grasp, grasp and lift, joint jumps, arm and hand clearance from the table), and a small MLP
per arm is fitted to the verdicts. Its logit is smooth in the palm pose, so
``-log sigmoid(logit)`` is an energy term (``bidex_refine.reach``).

What the field does not know: the other arm (arm-arm clearance stays with the exact filter)
and the object (the executor's plan checks the arm links against the cloud). The exact IK
filter remains the final check; the field only steers generation toward poses it will pass.

The file stores the fingerprint of what the labels came from (the arm MJCF, the layout, the
hand mount, the checker's settings): a field built for another arm is refused on load.
Library code: no ROS.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from torch import nn

from bidex_arm_ik.reachability import ReachabilityConfig
from bidex_common.arm import DEFAULT_LAYOUT, SIDES, DualArmLayout, arm_mjcf

#: where the shipped field lives (relative to the repository root)
REACH_FIELD = "models/reach_field.pt"
_FORMAT = "bidex-reach-field/2"
_DEFAULT_CHECKER = ReachabilityConfig()


class ReachFieldError(ValueError):
    """A field file that is missing, unreadable or built for another arm model."""


@dataclass(frozen=True)
class ReachFieldConfig:
    """How the field's training poses are drawn and how the MLP is fitted."""

    samples_per_arm: int = 100000  # per arm
    # palm positions are drawn uniformly in this box of the base frame: every palm of a
    # grasp of an object up to 0.7 m on the table (its centre within 0.1 m of (0.55, 0))
    lo: tuple[float, float, float] = (0.05, -0.65, -0.05)
    hi: tuple[float, float, float] = (1.05, 0.65, 0.75)
    hidden: int = 256
    layers: int = 3
    train_steps: int = 6000
    batch: int = 2048
    lr: float = 2e-3
    holdout: float = 0.1  # share of the samples kept out of training to measure accuracy
    # pairs of individually reachable poses, judged by the bimanual check (arm-arm clearance)
    pair_samples: int = 30000
    pair_min_m: float = 0.1
    pair_max_m: float = 0.8
    seed: int = 0


def arm_fingerprint(layout: DualArmLayout = DEFAULT_LAYOUT,
                    checker: ReachabilityConfig = _DEFAULT_CHECKER) -> str:  # fmt: skip
    """A short hash of everything the field's labels depend on."""
    text = json.dumps({"arm": arm_mjcf(), "layout": asdict(layout),
                       "checker": asdict(checker)}, sort_keys=True, default=str)  # fmt: skip
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def pose_features(pos: torch.Tensor, rot: torch.Tensor, config: ReachFieldConfig) -> torch.Tensor:
    """Palm position [..., 3] (scaled to [-1, 1] over the sampling box) and the nine entries
    of its rotation [..., 3, 3] -> features [..., 12]."""
    lo = torch.as_tensor(config.lo, dtype=pos.dtype)
    hi = torch.as_tensor(config.hi, dtype=pos.dtype)
    return torch.cat([2 * (pos - lo) / (hi - lo) - 1, rot.flatten(-2)], dim=-1)


class ReachField(nn.Module):
    """One MLP per arm: palm pose (base frame) -> logit that the arm can take the hand
    through pre-grasp, grasp and lift there."""

    def __init__(self, config: ReachFieldConfig = ReachFieldConfig()) -> None:
        super().__init__()
        self.config = config

        def mlp(inputs: int = 12) -> nn.Sequential:
            dims = [inputs] + [config.hidden] * config.layers
            mods: list[nn.Module] = []
            for a, b in zip(dims[:-1], dims[1:], strict=True):
                mods += [nn.Linear(a, b), nn.SiLU()]
            return nn.Sequential(*mods, nn.Linear(dims[-1], 1))

        self.arms = nn.ModuleList([mlp() for _ in SIDES])
        self.pair = mlp(2 * 12)
        self.meta: dict = {}

    def logit(self, pos: torch.Tensor, rot: torch.Tensor, side: int | None = None) -> torch.Tensor:
        """Logits of palm poses. ``side`` None: pos [..., 2, 3], rot [..., 2, 3, 3] in hand
        order (right, left) -> [..., 2]; ``side`` 0 / 1: pos [..., 3] -> [...] for that arm."""
        f = pose_features(pos, rot, self.config)
        if side is not None:
            return self.arms[side](f).squeeze(-1)
        return torch.stack([self.arms[h](f[..., h, :]).squeeze(-1) for h in range(len(SIDES))],
                           dim=-1)  # fmt: skip

    def pair_logit(self, pos: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
        """Logit that the two arms, each reaching its pose (pos [..., 2, 3], rot
        [..., 2, 3, 3]), also clear each other through the three phases -> [...]."""
        return self.pair(pose_features(pos, rot, self.config).flatten(-2)).squeeze(-1)

    def energy(self, pos: torch.Tensor, rot: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
        """softplus(margin - logit) per hand [..., 2], the pair head's term split evenly over
        the two hands; at margin 0 each is -log p: ~0 where the field is sure, growing
        linearly with the logit where it is not. A positive margin keeps pushing poses that
        are only just reachable (the field's boundary is where its errors are)."""
        arm = nn.functional.softplus(margin - self.logit(pos, rot))
        pair = nn.functional.softplus(margin - self.pair_logit(pos, rot))
        return arm + pair.unsqueeze(-1) / 2

    # --- files ------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, meta: dict) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save({"format": _FORMAT, "config": asdict(self.config),
                    "state_dict": self.state_dict(), "meta": meta}, tmp)  # fmt: skip
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, layout: DualArmLayout = DEFAULT_LAYOUT,
             checker: ReachabilityConfig = _DEFAULT_CHECKER) -> ReachField:  # fmt: skip
        """The field in ``path``; ReachFieldError when it is missing, corrupt, or was built
        for another arm model, layout or checker configuration."""
        path = Path(path)
        if not path.is_file():
            raise ReachFieldError(f"no reachability field at {path} "
                                  "(bidex train --model reach builds it)")  # fmt: skip
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            if not isinstance(blob, dict) or blob.get("format") != _FORMAT:
                raise ValueError(f"not a {_FORMAT} file")
            cfg = blob["config"]
            config = ReachFieldConfig(**{k: tuple(v) if isinstance(v, list) else v
                                         for k, v in cfg.items()})  # fmt: skip
            field = cls(config)
            field.load_state_dict(blob["state_dict"])
        except Exception as exc:  # noqa: BLE001 - any unreadable file gets one clear error
            raise ReachFieldError(f"cannot read the reachability field {path}: {exc}") from None
        field.meta = dict(blob.get("meta") or {})
        want = arm_fingerprint(layout, checker)
        if field.meta.get("arm_fingerprint") != want:
            raise ReachFieldError(f"the reachability field {path} was built for another arm "
                                  f"model or layout (fingerprint "
                                  f"{field.meta.get('arm_fingerprint')!r}, this one {want!r}); "
                                  "rebuild it with bidex train --model reach")  # fmt: skip
        field.eval()
        for p in field.parameters():
            p.requires_grad_(False)
        return field


@lru_cache(maxsize=2)
def _load_cached(path: str, mtime_ns: int) -> ReachField:
    return ReachField.load(path)


def load_field_cached(path: str | os.PathLike) -> ReachField:
    """:meth:`ReachField.load` of the default layout, kept per file and modification time."""
    path = Path(path)
    try:
        mtime = path.stat().st_mtime_ns
    except OSError:
        return ReachField.load(path)  # the error that names the missing file
    return _load_cached(str(path.resolve()), mtime)


# ------------------------------------------------------------------------------- labelling


def sample_palm_poses(n: int, config: ReachFieldConfig, rng: np.random.Generator
                      ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """n palm poses: positions uniform in the box, rotations uniform (Shoemake's quaternions)."""
    pos = rng.uniform(config.lo, config.hi, size=(n, 3))
    u1, u2, u3 = rng.random((3, n))
    w = np.sqrt(1 - u1) * np.sin(2 * math.pi * u2)
    x = np.sqrt(1 - u1) * np.cos(2 * math.pi * u2)
    y = np.sqrt(u1) * np.sin(2 * math.pi * u3)
    z = np.sqrt(u1) * np.cos(2 * math.pi * u3)
    rot = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)  # fmt: skip
    return pos, rot


_WORKER_CHECKER = None


def _label_chunk(args: tuple[str, np.ndarray, np.ndarray]) -> np.ndarray:
    global _WORKER_CHECKER
    from bidex_arm_ik.reachability import ReachabilityChecker

    if _WORKER_CHECKER is None:
        _WORKER_CHECKER = ReachabilityChecker()
    side, pos, rot = args
    out = np.zeros(len(pos), dtype=bool)
    T = np.eye(4)
    for i in range(len(pos)):
        T[:3, :3], T[:3, 3] = rot[i], pos[i]
        out[i] = _WORKER_CHECKER.check_arm(side, T).reachable
    return out


def _run_chunks(fn, jobs: list[tuple], workers: int, desc: str, total: int,
                progress: bool) -> np.ndarray:  # fmt: skip
    """``fn`` over ``jobs`` in ``workers`` processes (1: here), the bool results joined."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=desc, unit="pose", mininterval=1.0)
    parts = []

    def collect(results) -> None:
        for part in results:
            parts.append(part)
            if bar is not None:
                bar.update(len(part))

    if workers <= 1:
        collect(fn(job) for job in jobs)
    else:
        with ProcessPoolExecutor(workers) as pool:
            collect(pool.map(fn, jobs))
    if bar is not None:
        bar.close()
    return np.concatenate(parts) if parts else np.zeros(0, dtype=bool)


def label_poses(side: str, pos: np.ndarray, rot: np.ndarray, workers: int = 2,
                progress: bool = False, chunk: int = 500) -> np.ndarray:  # fmt: skip
    """The single-arm verdict of every palm pose (bool [N]), over ``workers`` processes."""
    jobs = [(side, pos[i:i + chunk], rot[i:i + chunk]) for i in range(0, len(pos), chunk)]
    return _run_chunks(_label_chunk, jobs, workers, f"label {side} arm", len(pos), progress)


# -------------------------------------------------------------------------------- training

#: the field's parts: one head per arm, and the pair head (the two arms clear of each other)
PARTS: tuple[str, ...] = (*SIDES, "pair")


@dataclass
class FieldFit:
    """Held-out agreement of a fitted field with the checker, per part (arm, or the pair)."""

    reachable_share: dict[str, float]
    accuracy: dict[str, float]
    false_reachable: dict[str, float]  # share of unreachable held-out poses called reachable
    false_unreachable: dict[str, float]  # share of reachable held-out poses called unreachable
    n_train: int
    n_holdout: int


def _fit_head(net: nn.Module, feats: torch.Tensor, y: torch.Tensor, config: ReachFieldConfig,
              gen: torch.Generator, fit: FieldFit, part: str, progress: bool) -> None:  # fmt: skip
    """Binary cross-entropy, Adam, cosine decay; the held-out agreement goes into ``fit``."""
    perm = torch.randperm(len(y), generator=gen)
    n_hold = int(round(config.holdout * len(y)))
    hold, train = perm[:n_hold], perm[n_hold:]
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.train_steps)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.train_steps, desc=f"fit {part}", unit="step", mininterval=1.0)
    for _ in range(config.train_steps):
        batch = train[torch.randint(len(train), (config.batch,), generator=gen)]
        loss = nn.functional.binary_cross_entropy_with_logits(net(feats[batch]).squeeze(-1),
                                                              y[batch])  # fmt: skip
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}", refresh=False)
    if bar is not None:
        bar.close()
    with torch.no_grad():
        pred = net(feats[hold]).squeeze(-1) > 0
    truth = y[hold] > 0.5
    fit.reachable_share[part] = float(y.mean())
    fit.accuracy[part] = float((pred == truth).float().mean())
    fit.false_reachable[part] = float((pred & ~truth).sum() / max(int((~truth).sum()), 1))
    fit.false_unreachable[part] = float((~pred & truth).sum() / max(int(truth.sum()), 1))
    fit.n_train, fit.n_holdout = fit.n_train + len(train), fit.n_holdout + n_hold


def fit_field(poses: dict[str, tuple[np.ndarray, np.ndarray]], labels: dict[str, np.ndarray],
              config: ReachFieldConfig = ReachFieldConfig(),
              progress: bool = False) -> tuple[ReachField, FieldFit]:  # fmt: skip
    """Fit the heads to the checker's verdicts: ``poses[side]`` = (pos [N, 3], rot [N, 3, 3])
    with ``labels[side]`` [N] per arm, and ``poses["pair"]`` = (pos [M, 2, 3], rot
    [M, 2, 3, 3]) with ``labels["pair"]`` [M] (both arms reach and clear each other; without
    a "pair" entry the pair head stays untrained). The field and its held-out agreement."""
    torch.manual_seed(config.seed)
    field = ReachField(config)
    gen = torch.Generator().manual_seed(config.seed)
    fit = FieldFit({}, {}, {}, {}, 0, 0)
    for part in PARTS:
        if part not in poses:
            continue
        pos, rot = (torch.as_tensor(a, dtype=torch.float32) for a in poses[part])
        feats = pose_features(pos, rot, config)
        if part == "pair":
            feats, net = feats.flatten(-2), field.pair
        else:
            net = field.arms[SIDES.index(part)]
        y = torch.as_tensor(labels[part], dtype=torch.float32)
        _fit_head(net, feats, y, config, gen, fit, part, progress)
    field.eval()
    return field, fit


def sample_pairs(poses: dict[str, tuple[np.ndarray, np.ndarray]], labels: dict[str, np.ndarray],
                 n: int, config: ReachFieldConfig, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """n hand pairs (pos [n, 2, 3], rot [n, 2, 3, 3]) made of poses each arm reaches alone,
    their palms ``pair_min_m``-``pair_max_m`` apart (the span of a bimanual grasp)."""
    ok = {s: np.flatnonzero(labels[s]) for s in SIDES}
    if any(len(v) == 0 for v in ok.values()):
        raise ValueError("no reachable pose of one arm to pair")
    pos_out, rot_out, have = [], [], 0
    while have < n:
        i = rng.choice(ok["right"], 4 * n)
        j = rng.choice(ok["left"], 4 * n)
        gap = np.linalg.norm(poses["right"][0][i] - poses["left"][0][j], axis=-1)
        keep = (gap >= config.pair_min_m) & (gap <= config.pair_max_m)
        i, j = i[keep], j[keep]
        pos_out.append(np.stack([poses["right"][0][i], poses["left"][0][j]], 1))
        rot_out.append(np.stack([poses["right"][1][i], poses["left"][1][j]], 1))
        have += len(i)
    return np.concatenate(pos_out)[:n], np.concatenate(rot_out)[:n]


def _label_pair_chunk(args: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    global _WORKER_CHECKER
    from bidex_arm_ik.reachability import ReachabilityChecker, pairs_reachable

    if _WORKER_CHECKER is None:
        _WORKER_CHECKER = ReachabilityChecker()
    return pairs_reachable(*args, checker=_WORKER_CHECKER)


def label_pairs(pos: np.ndarray, rot: np.ndarray, workers: int = 2, progress: bool = False,
                chunk: int = 250) -> np.ndarray:  # fmt: skip
    """The exact bimanual verdict of every pair (bool [M]), over ``workers`` processes."""
    jobs = [(pos[i:i + chunk], rot[i:i + chunk]) for i in range(0, len(pos), chunk)]
    return _run_chunks(_label_pair_chunk, jobs, workers, "label pairs", len(pos), progress)


def build_field(config: ReachFieldConfig = ReachFieldConfig(), workers: int = 2,
                progress: bool = False) -> tuple[ReachField, FieldFit, dict]:  # fmt: skip
    """Draw, label and fit: the field, its held-out fit and the labelled data (for pictures)."""
    rng = np.random.default_rng(config.seed)
    poses, labels = {}, {}
    for side in SIDES:
        poses[side] = sample_palm_poses(config.samples_per_arm, config, rng)
        labels[side] = label_poses(side, *poses[side], workers=workers, progress=progress)
    if config.pair_samples:
        poses["pair"] = sample_pairs(poses, labels, config.pair_samples, config, rng)
        labels["pair"] = label_pairs(*poses["pair"], workers=workers, progress=progress)
    field, fit = fit_field(poses, labels, config, progress=progress)
    field.meta = {"arm_fingerprint": arm_fingerprint(), "fit": asdict(fit)}
    return field, fit, {"poses": poses, "labels": labels}


# -------------------------------------------------------------------------------- pictures


def top_down_rotation(yaw: float) -> np.ndarray:
    """A palm facing down (palm normal, the palm frame's -y, along -z), fingers (+z of the palm
    frame) pointing along ``yaw`` in the table plane: the pose of a hand reaching over."""
    fingers = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y_axis = np.array([0.0, 0.0, 1.0])  # -y is the palm normal: down
    x_axis = np.cross(y_axis, fingers)
    return np.stack([x_axis, y_axis, fingers], axis=1)


def side_rotation(side: str) -> np.ndarray:
    """A palm facing the table's centre line from the arm's side (palm normal toward y = 0),
    fingers ahead (+x): the pose of a hand holding an object's flank."""
    normal = np.array([0.0, 1.0 if side == "right" else -1.0, 0.0])
    fingers = np.array([1.0, 0.0, 0.0])
    y_axis = -normal
    x_axis = np.cross(y_axis, fingers)
    return np.stack([x_axis, y_axis, fingers], axis=1)


def reach_map_png(field: ReachField, path: str | os.PathLike, height: float = 0.2,
                  layout: DualArmLayout = DEFAULT_LAYOUT, resolution: int = 90) -> Path:
    """p(reachable) over the table at palm height ``height`` for each arm, two palm
    orientations (from above, from the side), with the table outline and the arm bases."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = field.config
    xs = np.linspace(cfg.lo[0], cfg.hi[0], resolution)
    ys = np.linspace(cfg.lo[1], cfg.hi[1], resolution)
    gx, gy = np.meshgrid(xs, ys)
    pos = np.stack([gx, gy, np.full_like(gx, height)], -1).reshape(-1, 3)
    center, half = layout.table_box()
    fig, axes = plt.subplots(2, 2, figsize=(9, 8), constrained_layout=True)
    for col, side in enumerate(SIDES):
        for row, (label, rot) in enumerate((("palm down, fingers ahead", top_down_rotation(0.0)),
                                            ("palm toward the centre line",
                                             side_rotation(side)))):  # fmt: skip
            with torch.no_grad():
                r = torch.as_tensor(np.broadcast_to(rot, (len(pos), 3, 3)).copy(),
                                    dtype=torch.float32)  # fmt: skip
                p = torch.sigmoid(field.logit(torch.as_tensor(pos, dtype=torch.float32), r,
                                              side=col)).numpy()  # fmt: skip
            ax = axes[row, col]
            im = ax.imshow(p.reshape(gx.shape), origin="lower", vmin=0, vmax=1, cmap="viridis",
                           extent=(xs[0], xs[-1], ys[0], ys[-1]))  # fmt: skip
            ax.add_patch(plt.Rectangle((center[0] - half[0], center[1] - half[1]), 2 * half[0],
                                       2 * half[1], fill=False, ec="w", ls="--"))  # fmt: skip
            for s in SIDES:
                b = layout.base_pose(s)[0]
                ax.plot(b[0], b[1], "o", color="r" if s == side else "w", ms=7)
            ax.set_title(f"{side} arm, {label}", fontsize=9)
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
    fig.colorbar(im, ax=axes, shrink=0.6, label="p(reachable)")
    fig.suptitle(f"Reachability field at palm height {height:.2f} m (table dashed, bases dots)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
