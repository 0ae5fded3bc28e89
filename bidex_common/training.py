"""The loop the project's trainers share (the affordance model, the DDPM baseline): learning-rate
schedule, one optimiser step per batch, a loss that is not finite stops the run before the update
(so the last checkpoint stays usable), a JSON-lines log and a progress bar, checkpoints on a
cadence and where the run stops (time-sliced runs resume from them)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch


@dataclass
class TrainingState:
    """What a run has done so far: restored from a checkpoint on resume, saved with it."""

    step: int = 0
    elapsed_s: float = 0.0  # optimisation time over every call of the run
    history: list[dict] = field(default_factory=list)  # the logged entries
    saved_step: int = -1  # the step the checkpoint on disk holds (-1: none)


def run_training(model: torch.nn.Module, optimizer: torch.optim.Optimizer, state: TrainingState,
                 *, total_steps: int, lr_at: Callable[[int], float],
                 loss_at: Callable[[int], tuple[torch.Tensor, dict[str, float]]],
                 save: Callable[[], None], checkpoint: Path, log_path: Path, log_every: int,
                 checkpoint_every: int, grad_clip: float = 0.0, stop_after: int | None = None,
                 progress: bool = True, desc: str = "train") -> float:  # fmt: skip
    """Train from ``state.step`` to ``total_steps`` (at most ``stop_after`` steps in this call),
    updating ``state`` in place; the wall time of this call.

    ``loss_at(step)`` draws the step's batch and returns its loss and named extra values to log
    (e.g. ``{"loss_first": ...}``); ``save()`` writes the checkpoint at ``checkpoint`` from
    ``state`` (this loop sets ``state.saved_step`` before calling it). A loss that is not
    finite raises FloatingPointError naming the step and what the checkpoint holds."""
    from tqdm import tqdm

    def save_now() -> None:
        state.saved_step = state.step
        save()

    start = state.step
    window: list[tuple[float, ...]] = []
    names: tuple[str, ...] = ()
    t_run = time.perf_counter()
    model.train()
    bar = tqdm(total=total_steps, initial=state.step, disable=not progress, desc=desc,
               dynamic_ncols=True)  # fmt: skip
    try:
        while state.step < total_steps:
            if stop_after is not None and state.step - start >= stop_after:
                break
            t0 = time.perf_counter()
            lr = lr_at(state.step)
            for group in optimizer.param_groups:
                group["lr"] = lr
            loss, extra = loss_at(state.step)
            if not torch.isfinite(loss):
                kept = (f"{checkpoint} holds step {state.saved_step}" if state.saved_step >= 0
                        else "nothing saved")  # fmt: skip
                raise FloatingPointError(f"training loss is {loss.item()} at step {state.step} "
                                         f"({kept})")  # fmt: skip
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
            optimizer.step()
            state.step += 1
            state.elapsed_s += time.perf_counter() - t0
            names = tuple(extra)
            window.append((loss.item(), *(float(extra[k]) for k in names)))
            bar.update(1)
            if state.step % log_every == 0 or state.step == total_steps:
                means = np.mean(window, axis=0)
                entry = {"step": state.step, "loss": float(means[0]),
                         **{k: float(v) for k, v in zip(names, means[1:], strict=True)},
                         "lr": lr, "seconds": round(state.elapsed_s, 2)}  # fmt: skip
                state.history.append(entry)
                window.clear()
                bar.set_postfix({k: f"{entry[k]:.4f}" for k in ("loss", *names)})
                with open(log_path, "a") as f:
                    f.write(json.dumps(entry) + "\n")
            if state.step % checkpoint_every == 0 or state.step == total_steps:
                save_now()
    finally:
        bar.close()
    if state.saved_step != state.step:
        save_now()
    return time.perf_counter() - t_run
