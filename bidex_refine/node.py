"""The ``refine`` node: object cloud + affordance keypoints -> ranked bimanual grasps.

Run: ``python -m bidex_refine.node [--ros-args --params-file config/graph.yaml]``.

A thin adapter over :func:`bidex_refine.refine.refine_cloud` (SDF grid of the cloud in the
base frame, keypoint or random initialisation, the annealed optimiser with the table term) and
:mod:`bidex_common.ros_msgs`.

Service ``/refine/grasps`` (bidex_interfaces/RefineGrasps, reliable): ``cloud`` (PointCloud2
in ``base_frame``, fields x y z [normal_x normal_y normal_z]; normals missing -> estimated),
``first_keypoints`` / ``second_keypoints`` (base frame; one pair or several, cycled over the
candidates; keypoint methods only), ``method`` (empty -> parameter ``method``), ``steps`` and
``n_candidates`` (<= 0 -> the parameters ``steps`` / ``n_candidates``), ``seed``. The
response's ``grasps`` are ranked best first (lowest optimiser energy), wrist poses in the base
frame, ``energy``, ``score`` = 1 / (1 + energy) and ``method`` filled, finger joint names from
the hand model. ``success=false`` with a ``reason`` for an empty cloud, NaN/inf points, missing
fields, a cloud in another frame, too few points, missing or off-object keypoints, an unknown
method, a budget over ``max_steps`` / ``max_candidates``, a negative seed, or an optimisation
that does not finish within the request's ``timeout_s`` (<= 0 or above it:
``request_timeout_s``). Work whose requester is gone stops: a request naming its
``requester`` (a fully qualified node name) is stopped within ``WATCH_S`` once that node's
process is seen to leave or to be replaced by a new one (a respawn after it died), or once
``"<requester> <job_id>"`` comes on ``/refine/cancel`` (std_msgs/String, reliable: the
requester's own request was cancelled; a cancel that comes before its job is remembered, the
last ``CANCELS_KEPT`` of them); quoted request strings are bounded
(:func:`bidex_common.text.quote`).

Threads: the service sits in its own MutuallyExclusive callback group (one optimisation at a
time: two would only halve each other's CPU), and the optimisation itself runs in a daemon
worker thread that the callback waits on with the timeout, so the other callback groups (the
parameter services, the status timer) keep being served by the MultiThreadedExecutor while it
runs, and Ctrl-C never waits for an optimisation to end. The optimiser asks a stop flag
before every step: after a timeout or a requester's end it stops within one step.

Prints ``BIDEX_READY refine`` once set up and warmed up (the launcher waits for it).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from bidex_interfaces.srv import RefineGrasps
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from bidex_arm_ik.reach_field import load_field_cached
from bidex_arm_ik.reachability import pairs_reachable
from bidex_common import names
from bidex_common.ros_msgs import (
    PointCloudError,
    cloud_to_numpy,
    grasps_to_msgs,
    points_to_keypoints,
)
from bidex_common.ros_node import ManagedNode, declare_parameters, exit_process, spin_node
from bidex_common.text import clip, quote
from bidex_refine.defaults import GRAPH_CANDIDATES, GRAPH_STEPS
from bidex_refine.grasp_prior import load_prior_cached
from bidex_refine.methods import METHODS
from bidex_refine.refine import HAND_ASSIGNMENTS, RefineConfig, RefineError, refine_cloud

NODE_NAME = "refine"
READY_LINE = f"BIDEX_READY {NODE_NAME}"
#: how often a running job looks whether its requester is still there [s]
WATCH_S = 0.5
#: cancels (``"<requester> <job_id>"``) remembered for jobs that have not started yet
CANCELS_KEPT = 64

PARAMETERS: dict[str, tuple[object, str]] = {
    "method": ("ours", f"method when the request names none ({', '.join(sorted(METHODS))}; "
               "the 'poses' method ddpm is not served)"),
    "steps": (GRAPH_STEPS, "optimiser steps when the request gives <= 0 (one request on the 2-core "
              "dev machine shared with a 2-worker datagen job: 16 x 600 in 20-32 s, 16 x 1000 "
              "in 30-46 s; the grasp request's budget is 60 s end to end)"),
    "n_candidates": (GRAPH_CANDIDATES, "hand pairs optimised when the request gives <= 0"),
    "max_steps": (20000, "requests with more steps are rejected"),
    "max_candidates": (256, "requests with more candidates are rejected"),
    "max_grasps": (0, "return at most this many ranked grasps (0 = all candidates)"),
    "table_height": (0.0, "table top z in the base frame [m]"),
    "w_table": (125.0, "weight of the table penetration term (0 = no table)"),
    "grid_resolution": (128, "SDF grid samples along the cloud's longest side"),
    "grid_pad": (0.05, "SDF grid margin around the cloud [m]"),
    "surfel_radius": (0.0, "disk radius of each cloud point in the SDF [m] (0 = the cloud's "
                      "median point spacing)"),
    "normal_radius": (0.02, "normal estimation radius for clouds without normals [m]"),
    "hand_assignment": ("nearest_arm", "which hand takes the first keypoint: "
                        + ", ".join(HAND_ASSIGNMENTS)),
    "max_keypoint_distance": (0.05, "keypoints farther than this from the cloud are rejected [m]"),
    "min_points": (128, "clouds with fewer points are rejected"),
    "base_frame": ("base", "frame the request clouds and keypoints must be in (and the grasps')"),
    "request_timeout_s": (120.0, "answer failure when an optimisation takes longer [s]"),
    "torch_threads": (1, "torch intra-op threads (the graph's processes share the cores; "
                      "more threads than free cores slow every op down)"),
    "status_period_s": (60.0, "log requests served and their cost this often (0 = off)"),
    "grasp_prior": ("models/grasp_prior.npz", "grasp prior of the keypoint methods' "
                    "grasp-ready start (bidex train --model prior); relative paths are from "
                    "the checkout; missing or unreadable: those methods' requests fail with "
                    "the reason, random-init ones are still served"),
    "reach_field": ("models/reach_field.pt", "the arms' reachability field of the methods "
                    "with the arms in generation (ours-reach; bidex train --model reach); "
                    "relative paths are from the checkout; missing, unreadable or built for "
                    "another arm: those methods' requests fail with the reason"),
}  # fmt: skip


class RequestError(ValueError):
    """A request the node answers with success=false (the message is the reason)."""


class RefineNode(ManagedNode):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.p = p = declare_parameters(self, PARAMETERS)
        if int(p["torch_threads"]) > 0:
            torch.set_num_threads(int(p["torch_threads"]))
        # bad parameters (an unknown hand_assignment, a negative budget) fail here, at start
        self.defaults = self._config(str(p["method"]), int(p["steps"]), int(p["n_candidates"]), 0)
        # ReachFieldError is a ValueError: a missing or unreadable model fails only the
        # requests of the methods that need it, with this reason
        self.prior, self.prior_error = self._load_model("grasp_prior", load_prior_cached)
        self.reach_field, self.reach_error = self._load_model("reach_field", load_field_cached)
        self._worker_free = threading.Lock()  # held while an optimisation runs
        # the running job's "<requester> <job_id>" and the event its cancel sets; cancels
        # that came before their job (the cancel topic and the service are not ordered)
        self._job_lock = threading.Lock()
        self._job: tuple[str, threading.Event] | None = None
        self._cancels: collections.deque[str] = collections.deque(maxlen=CANCELS_KEPT)
        self.served = 0
        self.failed = 0
        self.request_s: list[float] = []

        work = MutuallyExclusiveCallbackGroup()
        io = MutuallyExclusiveCallbackGroup()
        self.create_service(RefineGrasps, names.REFINE_GRASPS, self._on_refine, callback_group=work)
        if float(p["status_period_s"]) > 0:
            self.create_timer(float(p["status_period_s"]), self._status, callback_group=io)
        self.create_subscription(String, names.REFINE_CANCEL, self._on_cancel,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
                                 callback_group=io)  # fmt: skip

    def _on_cancel(self, msg: String) -> None:
        """A requester cancelled its request: that job stops (another's does not)."""
        key = msg.data.strip()
        if not key:
            return
        with self._job_lock:
            self._cancels.append(key)
            if self._job is not None and self._job[0] == key:
                self._job[1].set()

    def _config(self, method: str, steps: int, n_candidates: int, seed: int) -> RefineConfig:
        p = self.p
        return RefineConfig(
            method=method, steps=steps, n_candidates=n_candidates, seed=seed,
            table_height=float(p["table_height"]), w_table=float(p["w_table"]),
            grid_resolution=int(p["grid_resolution"]), grid_pad=float(p["grid_pad"]),
            surfel_radius=float(p["surfel_radius"]) or None,
            normal_radius=float(p["normal_radius"]), hand_assignment=str(p["hand_assignment"]),
            max_keypoint_distance=float(p["max_keypoint_distance"]),
            max_grasps=int(p["max_grasps"]),
        )  # fmt: skip

    def _load_model(self, parameter: str, load) -> tuple[object | None, str]:
        """(model, "") from the file the parameter names (relative to the checkout), or
        (None, why) logged as an error."""
        path = Path(str(self.p[parameter]))
        if not path.is_absolute():
            path = Path(__file__).resolve().parents[1] / path
        try:
            model = load(path)
        except ValueError as exc:
            self.get_logger().error(str(exc))
            return None, str(exc)
        self.get_logger().info(f"{parameter}: {path}")
        return model, ""

    def warm_up(self) -> None:
        """A one-step refinement of a small sphere: builds the hand models and grid code paths
        (seconds on a cold start) before the first real request."""
        rng = np.random.default_rng(0)
        d = rng.normal(size=(256, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts = d * 0.08 + [0.55, 0.0, 0.1]
        cfg = RefineConfig(method="ours" if self.prior is not None else "ours-ray", steps=1,
                           n_candidates=1, grid_resolution=16, table_height=None,
                           hand_assignment="nearest_arm")  # fmt: skip
        refine_cloud(pts, d, pts[[0]], pts[[1]], cfg, prior=self.prior)

    def _status(self) -> None:
        recent = self.request_s[-100:]
        s = float(np.mean(recent)) if recent else 0.0
        self.get_logger().info(f"{self.served} requests served, {self.failed} failed, "
                               f"{s:.1f} s per request (last {len(recent)})")  # fmt: skip

    # ------------------------------------------------------------------ the service
    def _request_config(self, req) -> RefineConfig:
        p = self.p
        method = req.method.strip() or self.defaults.method
        if method not in METHODS:
            raise RequestError(f"unknown method {quote(method)}; known: "
                               f"{', '.join(sorted(METHODS))}")  # fmt: skip
        if req.seed < 0:
            raise RequestError(f"seed must be >= 0, got {req.seed}")
        m = METHODS[method]
        if m.init == "keypoints" and m.init_config.start == "prior" and self.prior is None:
            raise RequestError(f"method {method!r} starts from the grasp prior: "
                               f"{self.prior_error}")  # fmt: skip
        if m.reach is not None and self.reach_field is None:
            raise RequestError(f"method {method!r} places the arms: {self.reach_error}")
        steps = int(req.steps) if req.steps > 0 else self.defaults.steps
        n = int(req.n_candidates) if req.n_candidates > 0 else self.defaults.n_candidates
        if steps > int(p["max_steps"]):
            raise RequestError(f"steps {steps} > max_steps {p['max_steps']}")
        if n > int(p["max_candidates"]):
            raise RequestError(f"n_candidates {n} > max_candidates {p['max_candidates']}")
        return self._config(method, steps, n, int(req.seed))

    def _cloud(self, msg) -> tuple[np.ndarray, np.ndarray | None]:
        base = str(self.p["base_frame"])
        if msg.header.frame_id != base:
            raise RequestError(f"cloud frame {quote(msg.header.frame_id)} is not the base frame "
                               f"{base!r} (no transforms here: send base-frame clouds)")
        try:
            return cloud_to_numpy(msg, min_points=int(self.p["min_points"]))
        except PointCloudError as exc:
            raise RequestError(f"bad cloud: {exc}") from exc

    def _requester_gone(self, requester: str, known: set) -> str:
        """Why the node that sent the running request is gone ("" while it is there): its
        process's /rosout publisher has left, or a new process of that name has come (it was
        restarted: the old one, whose answer this would be, died)."""
        if not requester or not known:
            return ""
        now = self._rosout_gids(requester)
        if now - known:
            return f"the requester {clip(requester)} was restarted"
        if not now & known:
            return f"the requester {clip(requester)} went away"
        return ""

    def _rosout_gids(self, requester: str) -> set:
        ns, _, name = requester.rpartition("/")
        ns = ns or "/"
        return {tuple(i.endpoint_gid) for i in self.get_publishers_info_by_topic("/rosout")
                if i.node_name == name and i.node_namespace == ns}  # fmt: skip

    def _in_worker(self, fn: Callable, timeout: float, requester: str = "", job_id: str = ""):
        """``fn(should_stop)`` in a daemon worker thread; its value or exception, or
        RequestError after ``timeout`` seconds or once the node ``requester`` (a fully
        qualified name, "" = none watched) is gone. Then ``should_stop()`` turns true, and the
        optimisation, which asks it before every step, stops within a step and frees the
        worker for the next request."""
        t0 = time.monotonic()
        known = self._rosout_gids(requester) if requester else set()
        if not self._worker_free.acquire(timeout=timeout):
            raise RequestError(f"an earlier refinement is still running after {timeout:.0f} s")
        box: dict = {}
        done = threading.Event()
        give_up = threading.Event()
        cancel = threading.Event()
        key = f"{requester} {job_id}" if requester and job_id else ""
        with self._job_lock:
            self._job = (key, cancel) if key else None
            if key and key in self._cancels:
                cancel.set()

        def work() -> None:
            try:
                box["value"] = fn(give_up.is_set)
            except BaseException as exc:  # noqa: BLE001 - handed to the waiting callback
                box["error"] = exc
            finally:
                with self._job_lock:
                    if self._job is not None and self._job[1] is cancel:
                        self._job = None
                self._worker_free.release()
                done.set()

        threading.Thread(target=work, name="refine-worker", daemon=True).start()
        while not done.wait(max(0.0, min(WATCH_S, timeout - (time.monotonic() - t0)))):
            if cancel.is_set():
                give_up.set()
                raise RequestError(f"refinement stopped after {time.monotonic() - t0:.1f} s: "
                                   f"the requester {clip(requester)} cancelled it")  # fmt: skip
            gone = self._requester_gone(requester, known)
            if gone:
                give_up.set()
                raise RequestError(f"refinement stopped after {time.monotonic() - t0:.0f} s: "
                                   f"{gone}")  # fmt: skip
            if time.monotonic() - t0 >= timeout:
                give_up.set()
                raise RequestError(f"refinement did not finish within {timeout:.0f} s "
                                   "(the request's timeout_s, at most request_timeout_s); "
                                   "stopped")  # fmt: skip
        if "error" in box:
            raise box["error"]
        return box["value"]

    def _on_refine(self, req, resp):
        if not self.active:
            return self._fail(resp, self.inactive_reason())
        t0 = time.perf_counter()
        try:
            cfg = self._request_config(req)
            pts, nrm = self._cloud(req.cloud)
            first = points_to_keypoints(req.first_keypoints)
            second = points_to_keypoints(req.second_keypoints)
            limit = float(self.p["request_timeout_s"])
            wait = float(req.timeout_s)
            if not math.isfinite(wait):
                raise RequestError(f"timeout_s must be finite, got {wait}")
            res = self._in_worker(
                lambda should_stop: refine_cloud(pts, nrm, first, second, cfg,
                                                 frame=str(self.p["base_frame"]),
                                                 should_stop=should_stop, prior=self.prior,
                                                 reach_field=self.reach_field,
                                                 pair_check=pairs_reachable),
                min(wait, limit) if wait > 0 else limit, req.requester.strip(),
                req.job_id.strip())  # fmt: skip
            resp.grasps = grasps_to_msgs(res.grasps, res.energy, res.score, res.method,
                                         stamp=req.cloud.header.stamp)  # fmt: skip
        except (RequestError, RefineError, ValueError) as exc:
            return self._fail(resp, str(exc))
        except Exception as exc:  # noqa: BLE001 - the node must survive any bad request
            return self._fail(resp, f"{type(exc).__name__}: {exc}", error=True)
        resp.success = True
        t = res.timings
        resp.reason = (f"{len(res)} grasps ranked from {res.n_candidates} candidates x "
                       f"{res.steps} steps ({res.method}) in {t['total_s']:.1f} s (grid "
                       f"{t['grid_s']:.1f} s); best energy {res.energy[0]:.3f}")
        self.get_logger().info(resp.reason)
        self.served += 1
        self.request_s.append(time.perf_counter() - t0)
        del self.request_s[:-1000]
        return resp

    def _fail(self, resp, reason: str, error: bool = False):
        self.failed += 1
        resp.success, resp.reason = False, reason
        # One call site per severity: rclpy raises (and the node dies) when a call site
        # that logged at one severity logs at another.
        if error:
            self.get_logger().error(f"refinement failed: {reason}")
        else:
            self.get_logger().warning(f"refinement failed: {reason}")
        return resp


def main(argv: list[str] | None = None) -> int:
    return spin_node(RefineNode, NODE_NAME, READY_LINE,
                     start_errors=(ValueError,),
                     before_stop=None,  # the optimiser runs in a daemon thread: no waiting
                     argv=argv)


if __name__ == "__main__":
    exit_process(main())
