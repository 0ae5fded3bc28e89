"""The ``affordance`` node: an object cloud -> first/second-hand heatmaps and the keypoint pair.

Run: ``python -m bidex_affordance.node [--ros-args --params-file config/graph.yaml]``.

A thin adapter over :meth:`bidex_affordance.model.AffordanceNet.predict` (the PointNet++ with
the first-hand head and the conditional second-hand head) loaded by
:func:`bidex_affordance.checkpoint.load_checkpoint`, and :mod:`bidex_common.ros_msgs`.

Service ``/affordance/predict`` (bidex_interfaces/PredictAffordance, reliable):
``cloud`` (PointCloud2 in ``base_frame``, fields x y z [normal_x normal_y normal_z]; normals
missing -> estimated with open3d like the perception node does), ``selection`` ("argmax", the
default when empty, or "sample"), ``temperature`` (for "sample"; <= 0 -> the model's
DEFAULT_TEMPERATURE, 0.05), ``seed``,
``num_pairs`` (<= 1: one pair; ``sample`` draws every pair's first keypoint independently and
conditions its second map on it, so refinement candidates start from different pairs). The
response's ``result`` holds both heatmaps as PointCloud2 (the request's points, fields
x y z intensity float32, intensity in [0, 1], frame ``base_frame``, the request cloud's stamp;
the second map is pair 0's), pair 0's keypoints and their indices into the request cloud, and
every pair in ``first_keypoints`` / ``second_keypoints``. ``success=false`` with a ``reason``,
never a crash, for: no checkpoint (the node still starts and reports ready; it retries
loading on every request, so a checkpoint trained later is picked up), a corrupt or mismatched
checkpoint (CheckpointError's message), an empty cloud, NaN/inf points, missing x/y/z fields,
a cloud in another frame, fewer than ``min_points`` or more than ``max_points`` points, more
than ``max_pairs`` pairs.

Publishes after each successful prediction: ``/affordance/first_heatmap`` and
``/affordance/second_heatmap`` (sensor_msgs/PointCloud2, sensor-data QoS, as in the response)
and ``/affordance/keypoints`` (geometry_msgs/PoseArray, reliable: pair 0's first then second
keypoint, identity orientations).

Prints ``BIDEX_READY affordance`` once set up and warmed up (the launcher waits for it).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import torch
from bidex_interfaces.msg import AffordanceResult
from bidex_interfaces.srv import PredictAffordance
from geometry_msgs.msg import PoseArray
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2

from bidex_affordance.checkpoint import CheckpointError, load_checkpoint
from bidex_affordance.defaults import AFFORDANCE_CHECKPOINT
from bidex_affordance.inference import DEFAULT_TEMPERATURE
from bidex_common import names
from bidex_common.ros_msgs import (
    PointCloudError,
    cloud_to_numpy,
    header,
    keypoints_pose_array,
    keypoints_to_points,
    numpy_to_cloud,
)
from bidex_common.ros_node import ManagedNode, declare_parameters, exit_process, spin_node
from bidex_common.text import quote

NODE_NAME = "affordance"
READY_LINE = f"BIDEX_READY {NODE_NAME}"
ROOT = Path(__file__).resolve().parents[1]

PARAMETERS: dict[str, tuple[object, str]] = {
    "checkpoint": (AFFORDANCE_CHECKPOINT, "affordance checkpoint (bidex train); relative paths "
                   "from the working directory, else from the repository root"),
    "base_frame": ("base", "frame the request clouds must be in (and the outputs' frame)"),
    "min_points": (128, "clouds with fewer points are rejected"),
    "max_points": (65536, "clouds with more points are rejected (inference grows with N)"),
    "normal_radius": (0.02, "normal estimation radius for clouds without normals [m]"),
    "torch_threads": (1, "torch intra-op threads (the graph's processes share the cores; "
                      "more threads than free cores slow every op down)"),
    "max_pairs": (64, "requests for more keypoint pairs (num_pairs) are rejected"),
    "status_period_s": (60.0, "log predictions served and their cost this often (0 = off)"),
}  # fmt: skip

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


class RequestError(ValueError):
    """A request the node answers with success=false (the message is the reason)."""


class AffordanceNode(ManagedNode):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.p = p = declare_parameters(self, PARAMETERS)
        if int(p["torch_threads"]) > 0:
            torch.set_num_threads(int(p["torch_threads"]))
        self.checkpoint_arg = str(p["checkpoint"])
        self.checkpoint = self._resolve(self.checkpoint_arg)
        self.model = None
        self.model_error = ""
        self._load_model()
        self.busy = threading.Lock()  # held while a request is served (clean shutdown)
        self.served = 0
        self.failed = 0
        self.predict_s: list[float] = []

        work = MutuallyExclusiveCallbackGroup()  # one prediction at a time: the model is shared
        io = MutuallyExclusiveCallbackGroup()
        sd = qos_profile_sensor_data
        self.pub_first = self.create_publisher(PointCloud2, names.FIRST_HEATMAP, sd)
        self.pub_second = self.create_publisher(PointCloud2, names.SECOND_HEATMAP, sd)
        self.pub_keypoints = self.create_publisher(PoseArray, names.KEYPOINTS, RELIABLE)
        self.create_service(PredictAffordance, names.PREDICT_AFFORDANCE, self._on_predict,
                            callback_group=work)  # fmt: skip
        if float(p["status_period_s"]) > 0:
            self.create_timer(float(p["status_period_s"]), self._status, callback_group=io)

    @staticmethod
    def _resolve(path: str) -> Path:
        p = Path(path).expanduser()
        if p.is_absolute() or p.exists():
            return p
        return ROOT / p

    def _load_model(self) -> None:
        """Load the checkpoint, or remember why not (every request then fails with it)."""
        log = self.get_logger()
        if not self.checkpoint.is_file():
            self.model_error = (f"checkpoint {self.checkpoint_arg} not found: run `bidex "
                                "datagen` then `bidex train`, or set the checkpoint "
                                "parameter")  # fmt: skip
            log.warning(self.model_error)
            return
        try:
            self.model, config, _ = load_checkpoint(self.checkpoint)
        except CheckpointError as exc:
            self.model_error = str(exc)
            log.error(self.model_error)
            return
        self.model_error = ""
        log.info(f"loaded {config.mode} affordance model from {self.checkpoint}")

    def warm_up(self) -> None:
        """One small forward pass (allocations, lazy imports) before the first request."""
        import open3d  # noqa: F401 - normal estimation for clouds without normals

        if self.model is not None:
            rng = np.random.default_rng(0)
            pts = rng.normal(size=(1024, 3)).astype(np.float32) * 0.1
            self.model.predict(pts, pts / np.linalg.norm(pts, axis=1, keepdims=True))

    def _status(self) -> None:
        recent = self.predict_s[-100:]
        ms = 1e3 * float(np.mean(recent)) if recent else 0.0
        self.get_logger().info(f"{self.served} predictions served, {self.failed} failed, "
                               f"{ms:.0f} ms per prediction (last {len(recent)})")  # fmt: skip

    # ------------------------------------------------------------------ the service
    def _cloud(self, msg: PointCloud2) -> tuple[np.ndarray, np.ndarray]:
        base = str(self.p["base_frame"])
        if msg.header.frame_id != base:
            raise RequestError(f"cloud frame {quote(msg.header.frame_id)} is not the base frame "
                               f"{base!r} (no transforms here: send base-frame clouds)")
        try:
            pts, nrm = cloud_to_numpy(msg, min_points=int(self.p["min_points"]))
        except PointCloudError as exc:
            raise RequestError(f"bad cloud: {exc}") from exc
        if len(pts) > int(self.p["max_points"]):
            raise RequestError(f"cloud has {len(pts)} points, at most {self.p['max_points']} "
                               "are served (parameter max_points)")  # fmt: skip
        if nrm is None:
            from bidex_perception.cloud import estimate_normals

            nrm = estimate_normals(pts, float(self.p["normal_radius"]))
        return pts, nrm

    def _predict(self, req) -> dict:
        if self.model is None:
            self._load_model()  # trained since the last request?
            if self.model is None:
                raise RequestError(self.model_error)
        pts, nrm = self._cloud(req.cloud)
        selection = req.selection.strip() or "argmax"
        if selection not in ("argmax", "sample"):
            raise RequestError(f"selection must be 'argmax' or 'sample', got {quote(selection)}")
        temperature = float(req.temperature)
        if not np.isfinite(temperature) or temperature <= 0:
            temperature = DEFAULT_TEMPERATURE
        n_pairs = max(1, int(req.num_pairs))
        if n_pairs > int(self.p["max_pairs"]):
            raise RequestError(f"num_pairs {n_pairs} > {self.p['max_pairs']} (parameter "
                               "max_pairs)")  # fmt: skip
        gen = torch.Generator().manual_seed(int(req.seed))
        out = self.model.predict_pairs(pts, nrm, n_pairs, selection, temperature, gen)
        out["points"], out["selection"] = pts, selection
        return out

    def _on_predict(self, req, resp):
        if not self.active:
            return self._fail(resp, self.inactive_reason())
        with self.busy:
            t0 = time.perf_counter()
            try:
                out = self._predict(req)
                self._answer(req, resp, out)
            except (RequestError, ValueError) as exc:
                return self._fail(resp, str(exc))
            except Exception as exc:  # noqa: BLE001 - the node must survive any bad request
                return self._fail(resp, f"{type(exc).__name__}: {exc}", error=True)
            self.pub_first.publish(resp.result.first_heatmap)
            self.pub_second.publish(resp.result.second_heatmap)
            self.pub_keypoints.publish(keypoints_pose_array(out["keypoint_points"],
                                                            str(self.p["base_frame"]),
                                                            req.cloud.header.stamp))  # fmt: skip
            self.served += 1
            self.predict_s.append(time.perf_counter() - t0)
            del self.predict_s[:-1000]
            return resp

    def _answer(self, req, resp, out: dict) -> None:
        """Fill ``resp`` from a prediction (inside the request's try: a failure here is an
        answer with a reason too)."""
        stamp, base = req.cloud.header.stamp, str(self.p["base_frame"])
        pts = out["points"]
        first = np.clip(out["first_heatmap"], 0.0, 1.0)
        second = np.clip(out["second_heatmap"], 0.0, 1.0)
        first_ids, second_ids = out["first_indices"], out["second_indices"]
        i1, i2 = int(first_ids[0]), int(second_ids[0])
        kp = keypoints_to_points(pts[[i1, i2]])
        resp.result = AffordanceResult(
            header=header(base, stamp),
            first_heatmap=numpy_to_cloud(pts, intensity=first, frame_id=base, stamp=stamp),
            second_heatmap=numpy_to_cloud(pts, intensity=second, frame_id=base, stamp=stamp),
            first_keypoint=kp[0], second_keypoint=kp[1], first_index=i1, second_index=i2,
            first_keypoints=keypoints_to_points(pts[first_ids]),
            second_keypoints=keypoints_to_points(pts[second_ids]),
        )  # fmt: skip
        resp.success = True
        resp.reason = (f"{len(first_ids)} keypoint pair(s), the first #{i1} and #{i2} of "
                       f"{len(pts)} points ({1e3 * out['seconds']:.0f} ms, "
                       f"{out['selection']})")  # fmt: skip
        out["keypoint_points"] = pts[[i1, i2]]

    def _fail(self, resp, reason: str, error: bool = False):
        self.failed += 1
        resp.success, resp.reason = False, reason
        # One call site per severity: rclpy raises (and the node dies) when a call site
        # that logged at one severity logs at another.
        if error:
            self.get_logger().error(f"prediction failed: {reason}")
        else:
            self.get_logger().warning(f"prediction failed: {reason}")
        return resp


def main(argv: list[str] | None = None) -> int:
    return spin_node(AffordanceNode, NODE_NAME, READY_LINE,
                     start_errors=(ValueError,),
                     argv=argv)


if __name__ == "__main__":
    exit_process(main())
