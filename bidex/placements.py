"""``bidex placements``: which validated grasps the arms can execute -- every grasp x resting
face x yaw x position, IK filter then execution in MuJoCo, counted by outcome."""

from __future__ import annotations

import argparse
import os
import time
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

#: resting orientations of an object: which of its axes points down (rotation about x or y)
RESTING_FACES = {"up": (0.0, 0.0), "down": (180.0, 0.0), "x+": (90.0, 0.0), "x-": (-90.0, 0.0),
                 "y+": (0.0, 90.0), "y-": (0.0, -90.0)}  # fmt: skip


def load_valid_grasps(path: str | os.PathLike, object_id: str):
    """Validated object-frame grasps from a ``bidex datagen`` shard or a ``bidex synth`` file
    (only those its validator accepted)."""
    from bidex_common.grasp import BimanualGrasp

    path = Path(path)
    if not path.is_file():
        raise SystemExit(f"bidex placements: grasp file {path} does not exist")
    with np.load(path, allow_pickle=False) as d:
        if "grasp_wrist_pos" in d.files:  # a datagen shard: every stored grasp is valid
            return BimanualGrasp(d["grasp_wrist_pos"], d["grasp_wrist_rot"], d["grasp_joints"],
                                 d["grasp_first_hand"], "object", object_id)  # fmt: skip
    grasps, extra, _ = BimanualGrasp.load(path)
    if "success" in extra:
        grasps = grasps[np.flatnonzero(extra["success"])]
    return grasps


def placement_pose(asset, face: str, yaw_deg: float, xy) -> np.ndarray:
    """4x4 base <- object resting on ``face`` turned ``yaw_deg`` about z at ``xy``."""
    from scipy.spatial.transform import Rotation

    from bidex_common.arm import DEFAULT_LAYOUT

    rx, ry = RESTING_FACES[face]
    R = Rotation.from_euler("ZYX", [yaw_deg, ry, rx], degrees=True).as_matrix()  # Rz Ry Rx
    z = DEFAULT_LAYOUT.table_top_z - (np.asarray(asset.mesh.vertices) @ R.T)[:, 2].min()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [float(xy[0]), float(xy[1]), z]
    return T


def run_placements(object_id: str, grasp_file: str, yaws: int = 12,
                   positions=((0.55, 0.0), (0.45, 0.0)), log=print,
                   stride: int = 1) -> dict:  # fmt: skip
    """Every validated grasp (every ``stride``-th) x resting face x yaw x position: IK filter,
    then execution in MuJoCo; counts by outcome (why synthesized grasps do or do not execute)
    and, per executed placement, its outcome and the plan's clearances from the object (arm
    links and palms with the whole-hand capsule, as the planner checks; the arm links alone;
    the pre-shaped hands' probes)."""
    from scipy.spatial.transform import Rotation

    from bidex_arm_ik.execution import (
        ExecutionConfig,
        PlanError,
        arm_object_clearance,
        execute_on_sim,
        hand_object_clearance,
        palm_poses_of,
        transform_grasp,
    )
    from bidex_arm_ik.reachability import ReachabilityChecker
    from bidex_common.objects import load_object
    from bidex_sim_bridge.robot_sim import RobotSim

    asset = load_object(object_id)
    grasps = load_valid_grasps(grasp_file, object_id)
    grasps = grasps[np.arange(0, len(grasps), stride)]
    if len(grasps) == 0:
        raise SystemExit(f"bidex placements: no validated grasps in {grasp_file}")
    checker, cfg = ReachabilityChecker(), ExecutionConfig()
    outcomes: Counter = Counter()
    ik_reasons: Counter = Counter()
    by_clearance: dict[str, Counter] = {"arms clear": Counter(),
                                        "an arm link in the object": Counter()}
    successes = []
    executed: list[dict] = []  # every executed placement: its outcome and plan clearances
    t0 = time.perf_counter()
    placements = [(face, float(yaw), xy) for face in RESTING_FACES
                  for yaw in np.arange(yaws) * 360.0 / yaws for xy in positions]  # fmt: skip
    with RobotSim(asset, seed=0) as sim, \
            tqdm(total=len(placements) * len(grasps), desc="placements", unit="grasp") as bar:
        for face, yaw, xy in placements:
            T = placement_pose(asset, face, yaw, xy)
            gb = transform_grasp(grasps, T)
            points = np.asarray(asset.points) @ T[:3, :3].T + T[:3, 3]
            normals = np.asarray(asset.normals) @ T[:3, :3].T
            quat = Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
            for i in range(len(grasps)):
                palms = palm_poses_of(gb, i)
                r = checker.check_bimanual(palms["right"], palms["left"])
                if not r.reachable:
                    outcomes["ik filter: unreachable"] += 1
                    ik_reasons[r.reason.split(" (")[0]] += 1
                    continue
                sim.reset(object_pose=(T[:3, 3], quat))
                try:
                    plan, res = execute_on_sim(sim, gb, r.q, cfg, index=i)
                except PlanError as exc:
                    outcomes["plan: " + str(exc).split(" (")[0]] += 1
                    continue
                arm_gap = arm_object_clearance(plan, points)[0]
                clear = arm_gap >= cfg.arm_object_margin_m
                by_clearance["arms clear" if clear else "an arm link in the object"][
                    "success" if res.success else "failure"] += 1
                key = "executed: success" if res.success else (
                    "executed: " + res.reason.split(" (")[0].split(" cm")[0])
                outcomes[_bucket(key)] += 1
                executed.append({"grasp": i, "face": face, "yaw_deg": yaw, "xy": list(xy),
                                 "outcome": _bucket(key),
                                 "arm_object_clearance_m": round(arm_gap, 4),
                                 "arm_links_clearance_m": round(arm_object_clearance(
                                     plan, points, hands_in=())[0], 4),
                                 "hand_object_clearance_m": round(hand_object_clearance(
                                     plan, points, normals)[0], 4)})  # fmt: skip
                if res.success:
                    successes.append({"grasp": i, "face": face, "yaw_deg": yaw,
                                      "xy": list(xy),
                                      "lift_height_m": round(res.lift_height_m, 4)})
            bar.update(len(grasps))
    n = len(grasps) * len(RESTING_FACES) * yaws * len(positions)
    reachable = n - outcomes["ik filter: unreachable"]
    if log is not None:
        log(f"[placements] {object_id}: {len(grasps)} validated grasps x {n // len(grasps)} "
            f"placements = {n}; {reachable} reachable; {outcomes['executed: success']} lifted "
            f"and held")  # fmt: skip
    return {"object": object_id, "grasp_file": str(grasp_file), "stride": stride,
            "n_grasps": len(grasps),
            "faces": list(RESTING_FACES), "yaws": yaws, "positions": [list(p) for p in positions],
            "n_grasp_placements": n, "n_reachable": reachable,
            "n_success": outcomes["executed: success"],
            "outcomes": dict(outcomes.most_common()),
            "ik_rejections": dict(ik_reasons.most_common(12)),
            "executed_by_arm_clearance": {k: dict(v) for k, v in by_clearance.items()},
            "successes": successes,
            "executed": executed,
            "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip


def _bucket(key: str) -> str:
    """Outcome keys without the numbers (``the left arm`` / ``the right arm`` kept)."""
    for stem in ("the object moved", "the object rose only", "the object did not rise",
                 "the object dropped", "the object slid"):
        if stem in key:
            return key.split(stem)[0] + stem
    return key.split(" stopped")[0] + " stopped short" if " stopped " in key else key


def cmd_placements(args: argparse.Namespace) -> int:
    from bidex.provenance import write_result
    from bidex_common.objects import UnknownObjectError, load_object

    try:
        load_object(args.object)
    except UnknownObjectError as exc:
        raise SystemExit(f"bidex placements: {exc}") from None
    if args.yaws < 1 or args.stride < 1:
        raise SystemExit("bidex placements: --yaws and --stride must be >= 1")
    result = run_placements(args.object, args.grasps, args.yaws, stride=args.stride)
    for k, v in result["outcomes"].items():
        print(f"  {v:5d}  {k}")
    print(f"  executed, by the planner's arm-object clearance: "
          f"{result['executed_by_arm_clearance']}")
    write_result(args.json or f"out/placements_{args.object.replace('/', '_')}.json", result)
    return 0



def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("placements", help="which validated grasps the arms can execute: every "
                       "grasp x resting face x yaw, IK filter + execution in MuJoCo")
    p.add_argument("--object", required=True, help="library id")
    p.add_argument("--grasps", required=True,
                   help="bidex datagen shard or bidex synth .npz (validated grasps are used)")
    p.add_argument("--yaws", type=int, default=12, help="yaw angles per resting face")
    p.add_argument("--stride", type=int, default=1,
                   help="every N-th validated grasp (a subset that runs N times faster)")
    p.add_argument("--json", metavar="PATH", help="default out/placements_<object>.json")
    p.set_defaults(func=cmd_placements)
