"""Model checkpoints: atomic save, validated load.

A checkpoint is a ``torch.save`` of a plain dict that ``torch.load(weights_only=True)`` reads:

    {"format": "bidex-affordance", "format_version": 1,
     "config": JSON string of AffordanceConfig.to_dict(),
     "state_dict": {name: tensor}, "extra": {...}}

``extra`` holds training state and provenance (step, epoch, metrics, the command, an optimiser
state dict): plain Python values (str/int/float/bool/None, lists/tuples, dicts with string
keys) and tensors; numpy scalars and arrays are converted. Anything else raises TypeError at
save time, so a saved file always loads with ``weights_only=True``.

``load_checkpoint`` raises ``CheckpointError`` (a ValueError) naming the file when it is
missing, not a torch file (truncated, corrupt), from another format or format version, or
when its config and weights do not match (missing/unexpected keys, shapes).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from bidex_affordance.model import AffordanceConfig, AffordanceNet

FORMAT = "bidex-affordance"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


def _plain(x, where: str = "extra"):
    """Convert ``x`` to weights_only-loadable content (or raise TypeError)."""
    if x is None or isinstance(x, bool | int | str):
        return x
    if isinstance(x, float):
        return x
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    if isinstance(x, list | tuple):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(x)]
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            if not isinstance(k, str | int):
                raise TypeError(f"{where}: dict keys must be str or int, got {type(k).__name__}")
            out[k] = _plain(v, f"{where}[{k!r}]")
        return out
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"{where}: cannot store {type(x).__name__} in a checkpoint "
                    "(use plain Python values, numpy arrays or tensors)")


def save_checkpoint(path: str | os.PathLike, model: AffordanceNet,
                    config: AffordanceConfig | None = None, extra: dict | None = None) -> Path:
    """Write ``model`` (weights + config) and ``extra`` to ``path`` atomically (temp + rename)."""
    path = Path(path)
    config = config or model.config
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(config.to_dict(), sort_keys=True),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": _plain(dict(extra or {})),
    }
    return atomic_torch_save(payload, path)


def atomic_torch_save(payload: dict, path: Path) -> Path:
    """torch.save to a temp file in the same folder, fsync, rename: never a half file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_torch_payload(path: str | os.PathLike, what: str = "checkpoint") -> object:
    """``torch.load`` of a weights-only file, or CheckpointError naming ``what`` and ``path``
    (missing, truncated, corrupt)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} {path}: file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # zip, pickle, EOF, unsupported-global errors...
        raise CheckpointError(f"{what} {path}: not a readable torch checkpoint (truncated "
                              f"or corrupt?): {type(exc).__name__}: {exc}") from exc


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The validated raw payload of a checkpoint (format and version checked)."""
    path = Path(path)
    payload = load_torch_payload(path)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: not a {FORMAT} checkpoint")
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path}: format version {version!r}, this code reads "
                              f"version {FORMAT_VERSION}")
    for key in ("config", "state_dict", "extra"):
        if key not in payload:
            raise CheckpointError(f"checkpoint {path}: missing entry {key!r}")
    return payload


def load_checkpoint(path: str | os.PathLike) -> tuple[AffordanceNet, AffordanceConfig, dict]:
    """(model in eval mode, its config, extra) from a checkpoint, or CheckpointError."""
    payload = read_checkpoint(path)
    try:
        raw = payload["config"]
        config = AffordanceConfig.from_dict(json.loads(raw) if isinstance(raw, str) else raw)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path}: invalid model config: {exc}") from exc
    model = AffordanceNet(config)
    load_weights(model, payload["state_dict"], f"checkpoint {path}", f"{config.mode} model")
    return model, config, payload["extra"]


def load_weights(model: torch.nn.Module, state: object, what: str, kind: str) -> None:
    """Load ``state`` into ``model`` (strictly: every key, every shape; finite weights only)
    and put it in eval mode, or raise CheckpointError starting with ``what`` (the file)."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{what}: state_dict is not a dict")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        msg = str(exc).replace("\n", " ").replace("\t", "")
        raise CheckpointError(f"{what}: weights do not match its config ({kind}): {msg}") from exc
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{what}: non-finite weights in {bad[:3]}")
    model.eval()

