"""The bimanual grasp type shared by synthesis, validation, learning and the ROS graph."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bidex_common.hand import N_FINGER_JOINTS, SIDES, finger_joint_limits

FRAMES = ("object", "base")
# Joint values may sit this far outside a limit (float round-off of optimisers) and still count.
LIMIT_TOLERANCE = 1e-3
FORMAT_VERSION = 1


class GraspError(ValueError):
    """A grasp batch with a missing, wrong-shaped or non-physical field."""


@dataclass
class BimanualGrasp:
    """A batch of B bimanual grasps; B = 1 for a single grasp.

    Hands are stored in the fixed physical order ``SIDES`` = (right, left): index 0 is always
    the right hand. ``first_hand[b]`` says which of the two is the *first* hand of the
    affordance factorisation for grasp b. Wrist poses are palm frames of the ShadowHand MJCF
    (fingers along +z, palm facing -y) expressed in ``frame``.
    """

    wrist_pos: np.ndarray  # (B, 2, 3) metres
    wrist_rot: np.ndarray  # (B, 2, 3, 3)
    joints: np.ndarray  # (B, 2, 22) radians, ShadowHand order (see hand.finger_joint_names)
    first_hand: np.ndarray = field(default=None)  # (B,) int in {0, 1}; default 0 (right)
    frame: str = "object"
    object_id: str = ""

    def __post_init__(self) -> None:
        self.wrist_pos = np.asarray(self.wrist_pos, dtype=np.float64)
        self.wrist_rot = np.asarray(self.wrist_rot, dtype=np.float64)
        self.joints = np.asarray(self.joints, dtype=np.float64)
        if self.wrist_pos.ndim == 2:  # a single grasp given without the batch axis
            self.wrist_pos, self.wrist_rot, self.joints = (
                self.wrist_pos[None], self.wrist_rot[None], self.joints[None]
            )  # fmt: skip
        b = self.wrist_pos.shape[0] if self.wrist_pos.ndim else 0
        if self.first_hand is None:
            self.first_hand = np.zeros(b, dtype=np.int64)
        self.first_hand = np.asarray(self.first_hand, dtype=np.int64).reshape(-1)
        expected = {
            "wrist_pos": (b, 2, 3),
            "wrist_rot": (b, 2, 3, 3),
            "joints": (b, 2, N_FINGER_JOINTS),
            "first_hand": (b,),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise GraspError(
                    f"BimanualGrasp.{name} has shape {getattr(self, name).shape}, expected {shape}"
                    " (batch, hand in (right, left), ...)"
                )
        if self.frame not in FRAMES:
            raise GraspError(f"BimanualGrasp.frame must be one of {FRAMES}, got {self.frame!r}")
        if not np.isin(self.first_hand, (0, 1)).all():
            raise GraspError("BimanualGrasp.first_hand must contain only 0 (right) or 1 (left)")

    def __len__(self) -> int:
        return int(self.wrist_pos.shape[0])

    def __getitem__(self, idx: Any) -> BimanualGrasp:
        idx = np.atleast_1d(np.arange(len(self))[idx])
        return BimanualGrasp(
            self.wrist_pos[idx], self.wrist_rot[idx], self.joints[idx], self.first_hand[idx],
            self.frame, self.object_id,
        )  # fmt: skip

    @staticmethod
    def concatenate(parts: list[BimanualGrasp]) -> BimanualGrasp:
        if not parts:
            raise GraspError("cannot concatenate an empty list of grasps")
        return BimanualGrasp(
            np.concatenate([p.wrist_pos for p in parts]),
            np.concatenate([p.wrist_rot for p in parts]),
            np.concatenate([p.joints for p in parts]),
            np.concatenate([p.first_hand for p in parts]),
            parts[0].frame,
            parts[0].object_id,
        )

    def problems(self) -> list[str | None]:
        """Per grasp: None if usable, else a reason naming the offending field."""
        limits = np.stack([finger_joint_limits(s) for s in SIDES])  # (2, 22, 2)
        out: list[str | None] = []
        finite_pos = np.isfinite(self.wrist_pos).all(axis=(1, 2))
        finite_rot = np.isfinite(self.wrist_rot).all(axis=(1, 2, 3))
        finite_joints = np.isfinite(self.joints).all(axis=(1, 2))
        rtr = np.einsum("bhij,bhik->bhjk", self.wrist_rot, self.wrist_rot)
        orthonormal = np.abs(rtr - np.eye(3)).max(axis=(1, 2, 3)) < 1e-4
        det_ok = np.linalg.det(np.where(finite_rot[:, None, None, None], self.wrist_rot, 0)) > 0
        low = self.joints < limits[None, :, :, 0] - LIMIT_TOLERANCE
        high = self.joints > limits[None, :, :, 1] + LIMIT_TOLERANCE
        for b in range(len(self)):
            if not finite_pos[b]:
                out.append("wrist_pos is not finite")
            elif not finite_rot[b]:
                out.append("wrist_rot is not finite")
            elif not (orthonormal[b] and det_ok[b].all()):
                out.append("wrist_rot is not a rotation matrix")
            elif not finite_joints[b]:
                out.append("joints is not finite")
            elif low[b].any() or high[b].any():
                h, j = np.argwhere(low[b] | high[b])[0]
                out.append(
                    f"joints[{SIDES[h]}][{j}]={self.joints[b, h, j]:.4f} outside "
                    f"[{limits[h, j, 0]:.3f}, {limits[h, j, 1]:.3f}]"
                )
            else:
                out.append(None)
        return out

    def check(self) -> None:
        """Raise GraspError naming the first bad field of the first bad grasp."""
        for b, problem in enumerate(self.problems()):
            if problem is not None:
                raise GraspError(f"grasp {b}: {problem}")

    # --- storage -------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "wrist_pos": self.wrist_pos,
            "wrist_rot": self.wrist_rot,
            "joints": self.joints,
            "first_hand": self.first_hand,
        }

    def save(self, path: str | Path, extra: dict[str, np.ndarray] | None = None,
             meta: dict[str, Any] | None = None) -> None:  # fmt: skip
        """Write an .npz atomically (temp file + rename) with optional per-grasp extras."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = {"format_version": FORMAT_VERSION, "frame": self.frame,
                  "object_id": self.object_id, "sides": list(SIDES), **(meta or {})}  # fmt: skip
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **self.to_arrays(), **(extra or {}),
                                header=np.array(json.dumps(header)))  # fmt: skip
        tmp.replace(path)

    @staticmethod
    def load(path: str | Path) -> tuple[BimanualGrasp, dict[str, np.ndarray], dict[str, Any]]:
        """Read a file written by :meth:`save`: (grasps, extra arrays, header)."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"grasp file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except Exception as exc:  # zip/format errors have unhelpful messages of their own
            raise GraspError(f"grasp file {path} is not a readable .npz: {exc}") from exc
        if "header" not in arrays:
            raise GraspError(f"grasp file {path} has no header; was it written by bidex?")
        header = json.loads(str(arrays.pop("header")))
        if header.get("format_version") != FORMAT_VERSION:
            raise GraspError(
                f"grasp file {path} has format version {header.get('format_version')}, "
                f"this bidex reads {FORMAT_VERSION}"
            )
        missing = [k for k in ("wrist_pos", "wrist_rot", "joints") if k not in arrays]
        if missing:
            raise GraspError(f"grasp file {path} lacks field(s) {missing}")
        grasps = BimanualGrasp(
            arrays.pop("wrist_pos"), arrays.pop("wrist_rot"), arrays.pop("joints"),
            arrays.pop("first_hand", None), header.get("frame", "object"),
            header.get("object_id", ""),
        )  # fmt: skip
        return grasps, arrays, header
