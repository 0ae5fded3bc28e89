"""Annealed Langevin / Metropolis optimiser over a batch of hand pairs (DexGraspNet/BimanGrasp).

One iteration: RMSProp-preconditioned gradient step plus Langevin noise, resampling of
contact indices, then Metropolis acceptance on the proposal's energy at the current
temperature. ``bimanual`` coupling accepts or restores a pair as a whole; ``independent``
coupling (Uni2Bim) decides each hand on its own energy.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from bidex_refine.energy import GraspEnergy


@dataclass(frozen=True)
class AnnealingConfig:
    step_size: float = 0.005
    step_decay: float = 0.95
    step_decay_every: int = 50
    temperature: float = 18.0
    temperature_decay: float = 0.95
    temperature_decay_every: int = 30
    rmsprop_decay: float = 0.98
    # Langevin noise std = noise_scale * sqrt(2 * step * T / sqrt(ema)) per dimension
    # (BimanGrasp's form): wide exploration while hot, vanishing as T and the step decay.
    noise_scale: float = 0.1
    switch_probability: float = 0.5  # scaled by sqrt(T / T0) (BimanGrasp)
    # Return each candidate's lowest-energy state seen rather than its last one: while the
    # temperature is still high (short budgets) the last state carries Langevin jitter.
    keep_best: bool = True

    def step_at(self, t: int) -> float:
        return self.step_size * self.step_decay ** (t // self.step_decay_every)

    def temperature_at(self, t: int) -> float:
        return self.temperature * self.temperature_decay ** (t // self.temperature_decay_every)


@dataclass
class OptimizationResult:
    pose: torch.Tensor  # [B, 2, 31]
    contact_idx: torch.Tensor  # [B, 2, K]
    energy: torch.Tensor  # [B, 2] weighted per hand
    terms: dict[str, torch.Tensor]  # unweighted, [B, 2] each
    accept_rate: float
    wall_s: float
    history: list[float] = field(default_factory=list)  # mean pair energy per logged step
    # Intermediate states: {step: (pose, contact_idx)}. The schedules depend on the step
    # index only, so the state after k steps of a long run is what a k-step run returns.
    snapshots: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)


class OptimizationStopped(RuntimeError):
    """``optimize`` was asked to stop (its ``should_stop`` said so) before its last step."""


def optimize(energy: GraspEnergy, pose: torch.Tensor, contact_idx: torch.Tensor, steps: int,
             config: AnnealingConfig = AnnealingConfig(), seed: int = 0,
             progress: bool = False, log_every: int = 0,
             snapshot_steps: tuple[int, ...] = (),
             should_stop: Callable[[], bool] | None = None) -> OptimizationResult:  # fmt: skip
    """Run ``steps`` iterations from ``pose``/``contact_idx``; returns the final state.
    ``should_stop`` is asked before every step; when it says yes, OptimizationStopped is
    raised (a caller that gave up waiting frees the CPU instead of finishing unseen work)."""
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if pose.ndim != 3 or not torch.isfinite(pose).all():
        raise ValueError("start poses must be a finite [B, 2, 31] tensor")
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    independent = energy.config.coupling == "independent"
    n_cand = energy.hands.n_contact_candidates
    b = pose.shape[0]
    lower, upper = energy.hands.lower, energy.hands.upper

    def evaluate(p: torch.Tensor, idx: torch.Tensor):
        p = p.detach().requires_grad_(True)
        e = energy(p, idx)
        (grad,) = torch.autograd.grad(e.sum(), p)
        return e.detach(), grad

    pose = pose.detach().clone()
    idx = contact_idx.clone()
    e, grad = evaluate(pose, idx)
    # Seed the RMSProp average with the first squared gradient: a zero start would make the
    # first steps ~7x too long, which throws good keypoint initialisations away.
    ema = grad.square().mean(0)
    accepted = 0.0
    history: list[float] = []
    snapshots: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    best_pose, best_idx, best_e = pose.clone(), idx.clone(), e.clone()

    def current() -> tuple[torch.Tensor, torch.Tensor]:
        if config.keep_best:
            return best_pose.clone(), best_idx.clone()
        return pose.clone(), idx.clone()

    if 0 in snapshot_steps:
        snapshots[0] = current()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc="optimise", unit="step", leave=False, mininterval=0.5)
    for t in range(steps):
        if should_stop is not None and should_stop():
            if bar is not None:
                bar.close()
            raise OptimizationStopped(f"stopped after {t} of {steps} steps")
        step, temp = config.step_at(t), config.temperature_at(t)
        mu = config.rmsprop_decay
        ema = mu * ema + (1 - mu) * grad.square().mean(0)
        rms = ema.sqrt() + 1e-6
        noise = torch.randn(pose.shape, generator=gen, dtype=pose.dtype)
        noise_std = config.noise_scale * torch.sqrt(2 * step * temp / rms)
        proposal = pose - step / rms * grad + noise_std * noise
        # Project the joints onto their limits (hardware cannot leave them; a clipped-afterwards
        # grasp would not be the one the energy scored).
        proposal[..., 9:] = torch.maximum(torch.minimum(proposal[..., 9:], upper), lower)
        p_switch = config.switch_probability * math.sqrt(temp / config.temperature)
        switch = torch.rand(idx.shape, generator=gen) < p_switch
        new_idx = torch.where(switch, torch.randint(n_cand, idx.shape, generator=gen), idx)
        e_new, grad_new = evaluate(proposal, new_idx)
        if independent:  # each hand decides alone on its own energy
            delta = e - e_new
            u = torch.rand(b, 2, generator=gen)
            finite = torch.isfinite(e_new)
        else:  # one draw per pair: both hands move together or are both restored
            delta = (e - e_new).sum(-1, keepdim=True).expand(b, 2)
            u = torch.rand(b, 1, generator=gen).expand(b, 2)
            finite = torch.isfinite(e_new).all(-1, keepdim=True).expand(b, 2)
        accept = (u < torch.exp((delta / temp).clamp(max=0))) & finite
        pose = torch.where(accept[..., None], proposal, pose)
        idx = torch.where(accept[..., None], new_idx, idx)
        e = torch.where(accept, e_new, e)
        grad = torch.where(accept[..., None], grad_new, grad)
        if config.keep_best:  # per pair (bimanual) or per hand (independent)
            if independent:
                better = e < best_e
            else:
                better = (e.sum(-1) < best_e.sum(-1))[:, None].expand(b, 2)
            best_pose = torch.where(better[..., None], pose, best_pose)
            best_idx = torch.where(better[..., None], idx, best_idx)
            best_e = torch.where(better, e, best_e)
        accepted += accept.float().mean().item()
        if log_every and t % log_every == 0:
            history.append(float(e.sum(-1).mean()))
        if t + 1 in snapshot_steps:
            snapshots[t + 1] = current()
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    pose, idx = current()
    with torch.no_grad():
        terms = energy.terms(pose, idx)
        e = energy.weighted(terms)
    return OptimizationResult(pose, idx, e, terms, accepted / max(steps, 1),
                              time.perf_counter() - t0, history, snapshots)  # fmt: skip
