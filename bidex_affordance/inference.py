"""Keypoint pairs for refinement: from the trained model (``ours``) or from labels (``oracle``).

The model predicts *where* the first and second hand go, not *which* hand goes where. Hands
are assigned by a geometric rule that any user can reproduce on a real robot: the right hand
takes the keypoint with the smaller y coordinate (the right arm stands at -y in
``bidex_common.arm.DualArmLayout``), so the two arms never cross. ``first_hand`` records which
physical hand got the first keypoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# re-exported (inference.DEFAULT_SELECTION, .DEFAULT_TEMPERATURE); torch-free readers import
# them from bidex_affordance.defaults
from bidex_affordance.defaults import DEFAULT_SELECTION, DEFAULT_TEMPERATURE
from bidex_affordance.model import AffordanceNet


@dataclass
class KeypointPairs:
    keypoints: np.ndarray  # [B, 2, 3] (right, left) hand keypoints
    first_hand: np.ndarray  # [B] 0 = right hand took the first keypoint, 1 = left
    first_index: np.ndarray  # [B] indices into the cloud
    second_index: np.ndarray  # [B]

    def __len__(self) -> int:
        return len(self.keypoints)

    def take(self, index: np.ndarray) -> KeypointPairs:
        """The pairs at ``index`` (an index array into the B pairs)."""
        return KeypointPairs(self.keypoints[index], self.first_hand[index],
                             self.first_index[index], self.second_index[index])  # fmt: skip


def pairs_by_y(points: np.ndarray, first_index: np.ndarray, second_index: np.ndarray
               ) -> KeypointPairs:  # fmt: skip
    """(first, second) keypoint indices -> (right, left) keypoints by the project's one
    hand-assignment policy, :func:`bidex_refine.refine.assign_hands`, in its object-frame mode
    (``by_y``)."""
    from bidex_refine.refine import assign_hands

    first_index = np.asarray(first_index, dtype=np.int64).reshape(-1)
    second_index = np.asarray(second_index, dtype=np.int64).reshape(-1)
    pairs, first_hand = assign_hands(points[first_index], points[second_index], "by_y")
    return KeypointPairs(pairs.astype(np.float64), first_hand, first_index, second_index)


def model_keypoint_pairs(model: AffordanceNet, points: np.ndarray, normals: np.ndarray, n: int,
                         selection: str = DEFAULT_SELECTION,
                         temperature: float = DEFAULT_TEMPERATURE,
                         seed: int = 0) -> KeypointPairs:  # fmt: skip
    """``n`` keypoint pairs from one cloud (:meth:`AffordanceNet.predict_pairs`: first keypoints
    drawn from the first-hand map, ``sample`` = softmax with ``temperature`` for diversity,
    ``argmax`` = all the same; then each one's conditional second-hand map and its keypoint),
    hands assigned by the y rule."""
    out = model.predict_pairs(points, normals, n, selection, temperature,
                              torch.Generator().manual_seed(int(seed)))  # fmt: skip
    # predict_pairs has validated the cloud; the same float32 points it indexed
    return pairs_by_y(np.asarray(points, dtype=np.float32), out["first_indices"],
                      out["second_indices"])  # fmt: skip


def label_keypoint_pairs(points: np.ndarray, label_pairs: np.ndarray, n: int, seed: int = 0
                         ) -> KeypointPairs:  # fmt: skip
    """``n`` pairs drawn (with replacement) from an object's ground-truth (right, left)
    keypoint indices [G, 2] of valid grasps: the oracle's initialisation. The first hand is
    drawn at random (both orders of a valid pair are cooperative pairs)."""
    label_pairs = np.asarray(label_pairs, dtype=np.int64)
    if label_pairs.ndim != 2 or label_pairs.shape[1] != 2 or len(label_pairs) == 0:
        raise ValueError(f"label pairs must be a non-empty [G, 2] array, got {label_pairs.shape}")
    rng = np.random.default_rng(seed)
    pick = label_pairs[rng.integers(len(label_pairs), size=n)]
    points = np.asarray(points, dtype=np.float64)
    keypoints = np.stack([points[pick[:, 0]], points[pick[:, 1]]], axis=1)
    first_hand = rng.integers(2, size=n)
    first_index = pick[np.arange(n), first_hand]
    second_index = pick[np.arange(n), 1 - first_hand]
    return KeypointPairs(keypoints, first_hand.astype(np.int64), first_index, second_index)
