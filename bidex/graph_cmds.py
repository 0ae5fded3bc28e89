"""Commands that drive the ROS 2 grasp graph: ``bidex trials`` and ``bidex bench graph``.

``bidex bench graph`` launches the whole graph (:data:`bidex.launcher.DEFAULT_NODES`, real
processes, real DDS on loopback, a domain of its own), asks the executor for one grasp
(``/bidex/grasp`` with execute) through :class:`bidex.client.BidexClient` in a client process,
and reports the latency of every step (spawn, perception, affordance, refine, ik, the five
execution phases, total) as the executor measured it, the client's wall time, the graph's
start-up time and the peak RSS of all its processes together (the project's budgets: <= 60 s
per request, <= 6 GiB RSS).

``bidex trials`` is the sim trial protocol of issue 6 section 6, after the paper's real-robot
study: N objects (seen and unseen) x M trials, each trial a random object pose on the table
(upright, random yaw, +-5 cm around the table centre), a camera with depth noise and an
extrinsic calibration error, and success counted only when every stage passes: perception
(an object cloud from the noisy RGB-D frame and the erroneous extrinsic), the affordance
keypoints (``ours``), refinement, the IK reachability filter (workspace, arm-arm and arm-table
collisions), the executor's choice (the best-ranked reachable grasp whose arm links stay off the
sensed cloud), and execution (collision-free approach --
nothing pushed before the fingers close -- actuation, lift >= 10 cm and still held after the
2 s hold, from the ground-truth pose). Methods run on the same poses (paired). It runs
*in-process* through the same library functions the nodes call
(:func:`bidex_perception.cloud.object_cloud`, ``AffordanceNet.predict``,
:func:`bidex_refine.refine.refine_cloud`, :class:`bidex_arm_ik.reachability.ReachabilityChecker`,
:func:`bidex_arm_ik.execution.build_plan` / :func:`~bidex_arm_ik.execution.run_plan`) on an
in-process :class:`bidex_sim_bridge.robot_sim.RobotSim`: over DDS each trial would add the
sim's real-time execution (~12 s) and the message transport, not a different computation. The
JSON says so (``pipeline``). Rows follow the project's results contract
(``results/sim_trials.json``: rows ``{method, trials, successes}``) plus the per-stage
failure counts and every trial.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from bidex.paths import ROOT, repo_path

#: the demo's grasp request (`make demo`, `bidex bench graph`): a seen instance and a seed whose
#: single attempt lifts it through the graph -- of seeds 0-4, all but 3 did with the shipped
#: checkpoint (README)
DEMO_OBJECT = "bucket/000"
DEMO_SEED = 0
#: seen (000, 001 instances) and unseen (010) objects of the trial protocol
TRIAL_OBJECTS = ("box/000", "pot/000", "bucket/000", "basin/001", "kettle/000",
                 "bucket/010", "basin/010", "jug/010", "kettle/010")  # fmt: skip
QUICK_OBJECTS = ("box/000", "bucket/010")
CHECKPOINT = "models/affordance.pt"


# ----------------------------------------------------------------------------- the graph


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of one process."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _group_usage(pgid: int) -> tuple[int, float]:
    """(RSS [kB], CPU [s]) of every process in process group ``pgid`` (a node and whatever
    it started)."""
    rss, cpu = 0, 0.0
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if os.getpgid(int(d.name)) == pgid:
                rss += _rss_kb(int(d.name))
                cpu += _cpu_s(int(d.name))
        except (ProcessLookupError, PermissionError):
            continue
    return rss, cpu


class RssSampler:
    """Samples the graph's RSS (all node process groups) every ``period`` seconds, and the CPU
    seconds each node spent between :meth:`mark` and :meth:`stop`."""

    def __init__(self, graph, period: float = 0.5) -> None:
        self.graph, self.period = graph, period
        self.peak_total_mb = 0.0
        self.peak_mb: dict[str, float] = {}
        self.cpu_s: dict[str, float] = {}
        self._cpu0: dict[str, float] | None = None
        self._marked = 0.0
        self._result: dict | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            total = 0.0
            for name, pid in self.graph.pids().items():
                kb, cpu = _group_usage(pid) if pid else (0, 0.0)
                self.peak_mb[name] = max(self.peak_mb.get(name, 0.0), kb / 1024)
                self.cpu_s[name] = cpu
                total += kb / 1024
            self.peak_total_mb = max(self.peak_total_mb, total)

    def mark(self) -> None:
        """Start of the measured request: CPU seconds count from here."""
        self._cpu0 = {n: _group_usage(p)[1] if p else 0.0 for n, p in self.graph.pids().items()}
        self._marked = time.monotonic()

    def stop(self) -> dict:
        if self._result is not None:
            return self._result
        self._stop.set()
        self._thread.join(timeout=5.0)
        out = {"peak_total_mb": round(self.peak_total_mb, 1),
               "peak_per_node_mb": {k: round(v, 1) for k, v in self.peak_mb.items()}}
        if self._cpu0 is not None:
            now = {n: _group_usage(p)[1] if p else 0.0 for n, p in self.graph.pids().items()}
            out["request_cpu_s"] = {n: round(now[n] - self._cpu0.get(n, 0.0), 1) for n in now}
            out["request_wall_s"] = round(time.monotonic() - self._marked, 1)
        self._result = out
        return out


def free_domain_id() -> int:
    """A ROS_DOMAIN_ID for a private graph: 74 + a slot of 28 that no other live process holds
    (74-101; the tests use 1-72, and ids above 101 can meet Linux's ephemeral ports)."""
    from bidex.ros_env import claim_slot

    return 74 + claim_slot("graph", 28)


@dataclass(frozen=True)
class GraphRequest:
    """One grasp request of :func:`requests_through_graph` (0 = the refine node's default)."""

    object_id: str
    method: str
    steps: int = 0
    n_candidates: int = 0
    seed: int = 0
    execute: bool = True
    png: str | None = None
    title: str = ""


@dataclass
class GraphRun:
    """What :func:`requests_through_graph` measured: one answer and client wall time per
    request, in order."""

    answers: list[dict]  # bidex.client GraspResult.to_dict() (+ png), or {"success": False, ...}
    ready_s: float
    client_s: list[float]
    rss: dict
    nodes: list[str]
    log_tail: list[str] = field(default_factory=list)
    node_exits: list[str] = field(default_factory=list)  # launcher lines: a node exited
    # nodes that exited by themselves after the last answer, before the shutdown began
    exits_after: list[str] = field(default_factory=list)


def _client_request(req: GraphRequest, domain: int, timeout: float) -> dict:
    """Send one grasp request from a client process; its answer or a failure saying why."""
    from bidex.ros_env import ros_env

    argv = [sys.executable, "-m", "bidex.client", "grasp", f"object={req.object_id}",
            f"method={req.method}", f"steps={req.steps}", f"n_candidates={req.n_candidates}",
            f"seed={req.seed}", f"execute={int(req.execute)}", f"timeout={timeout}",
            "wait=120"]  # fmt: skip
    if req.png:
        argv += [f"png={req.png}", f"title={req.title}"]
    try:
        proc = subprocess.run(argv, env=ros_env(domain), cwd=ROOT, capture_output=True,
                              text=True, timeout=timeout + 180)  # fmt: skip
    except subprocess.TimeoutExpired:
        return {"success": False, "reason": f"client got no answer within {timeout + 180:.0f} s"}
    out = proc.stdout.strip()
    start = out.find("{")
    try:
        answer = json.loads(out[start:]) if start >= 0 else None
    except json.JSONDecodeError:  # a garbled answer is one failed request, not a failed run
        answer = None
    if proc.returncode != 0 or answer is None:
        return {"success": False, "reason": f"client failed (exit {proc.returncode}): "
                f"{proc.stderr.strip()[-1500:]}"}  # fmt: skip
    return answer


def requests_through_graph(requests: list[GraphRequest], domain_id: int | None = None,
                           ready_timeout: float = 300.0, request_timeout: float = 600.0,
                           parameters: dict | None = None, log=print,
                           log_file: str | os.PathLike | None = None,
                           until: Callable[[dict], bool] | None = None) -> GraphRun:  # fmt: skip
    """Launch the whole graph once, send the grasp requests one after another from client
    processes, shut down. ``log_file``: every (prefixed) output line of every node goes there
    too. ``until(answer)`` true: send no further request (fewer answers than requests)."""
    from bidex.launcher import DEFAULT_NODES, LaunchError, launch

    domain = free_domain_id() if domain_id is None else int(domain_id)
    lines: list[str] = []
    exits: list[str] = []
    fh = None
    if log_file is not None:
        Path(log_file).parent.mkdir(parents=True, exist_ok=True)
        fh = open(log_file, "w", buffering=1)  # noqa: SIM115 - closed in the finally below

    def sink(line: str) -> None:
        lines.append(line)
        del lines[:-400]
        if fh is not None:
            fh.write(line + "\n")
        if line.startswith("[launcher]") and "exited with code" in line:
            exits.append(line)
        if log is not None and ("WARN" in line or "ERROR" in line or "[launcher]" in line
                                or "grasp request" in line or "execution:" in line):
            log(line)

    graph = launch(DEFAULT_NODES, domain_id=domain, parameters=parameters, log=sink)
    rss = RssSampler(graph)
    try:
        try:
            ready = graph.wait_ready(ready_timeout)
        except LaunchError as exc:
            failed = {"success": False, "reason": f"graph did not start: {exc}"}
            return GraphRun([dict(failed) for _ in requests], 0.0, [0.0] * len(requests),
                            rss.stop(), list(DEFAULT_NODES), lines[-60:], exits)  # fmt: skip
        if log is not None:
            log(f"[graph] ready in {ready:.1f} s (ROS_DOMAIN_ID={domain})")
        answers, walls = [], []
        rss.mark()  # CPU seconds per node count over all the requests
        for req in requests:
            if log is not None:
                log(f"[graph] requesting a grasp of {req.object_id} with {req.method} "
                    f"(seed {req.seed})")
            t1 = time.monotonic()
            answers.append(_client_request(req, domain, request_timeout))
            walls.append(time.monotonic() - t1)
            if until is not None and until(answers[-1]):
                break
        during = list(exits)
        run = GraphRun(answers, ready, walls, rss.stop(), list(DEFAULT_NODES), lines[-60:],
                       during)  # fmt: skip
    finally:
        rss.stop()
        graph.shutdown()
        if fh is not None:
            fh.close()
    run.exits_after = exits[len(during):]
    return run


def choose_method(method: str, checkpoint: str | os.PathLike = CHECKPOINT,
                  log=print) -> tuple[str, str]:  # fmt: skip
    """(method to run, note): ``ours`` without a trained checkpoint falls back to bimangrasp."""
    from bidex_refine.methods import METHODS

    if method in METHODS and METHODS[method].init == "keypoints":
        path = repo_path(checkpoint)
        if not path.is_file():
            note = (f"no trained affordance checkpoint at {path} (`bidex datagen` then "
                    f"`bidex train` make one): method {method} needs it; falling back to "
                    "bimangrasp (random initialisation)")  # fmt: skip
            if log is not None:
                log(f"[graph] NOTE: {note}")
            return "bimangrasp", note
    return method, ""


def parse_seeds(text: str) -> list[int]:
    """``"3"`` -> [3]; ``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,2,7"`` -> [0, 2, 7]."""
    seeds: list[int] = []
    try:
        for part in str(text).split(","):
            lo, sep, hi = part.strip().partition("-")
            seeds += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
    except ValueError:
        raise ValueError(f"seeds {text!r}: give N, A-B or a comma list of them") from None
    if not seeds:
        raise ValueError(f"seeds {text!r}: no seed")
    return seeds


def bench_graph(args: argparse.Namespace) -> dict:
    """Latency per phase and outcome of grasp requests through one launched graph
    (``bidex bench graph``): one request per seed, the same object."""
    quick = bool(getattr(args, "quick", False))
    object_id = getattr(args, "object", None) or DEMO_OBJECT
    try:
        seeds = parse_seeds(getattr(args, "seeds", None) or str(DEMO_SEED))
    except ValueError as exc:
        raise SystemExit(f"bidex bench graph: {exc}") from None
    method, note = choose_method("ours")
    steps, n = (50, 4) if quick else (0, 0)  # 0 = the refine node's defaults (graph.yaml)
    log_file = Path("out") / "bench_graph.log"
    run = requests_through_graph(
        [GraphRequest(object_id, method, steps, n, seed=s) for s in seeds], log_file=log_file)
    requests = []
    for seed, a, wall in zip(seeds, run.answers, run.client_s, strict=True):
        timings = a.get("timings", {})
        verdict = (f"lifted {a.get('lift_height_m')} m" if a.get("success")
                   else f"failure: {a.get('reason')}")  # fmt: skip
        print(f"[bench graph] seed {seed}: {verdict}")
        for k, v in timings.items():
            print(f"  {k:>10}: {v:7.2f} s")
        total = timings.get("total")
        requests.append({
            "seed": seed, "success": bool(a.get("success")), "reason": a.get("reason", ""),
            "lift_height_m": a.get("lift_height_m"), "energy": a.get("energy"),
            "phases_s": timings, "request_total_s": total,
            "within_budget": None if total is None else bool(total <= 60.0),
            "client_wall_s": round(wall, 2),
        })  # fmt: skip
    totals = [r["request_total_s"] for r in requests if r["request_total_s"] is not None]
    n_ok = sum(r["success"] for r in requests)
    print(f"[bench graph] {object_id}, {method}: {n_ok}/{len(requests)} requests lifted the "
          f"object; request total median {np.median(totals) if totals else float('nan'):.1f} s; "
          f"graph start-up {run.ready_s:.1f} s; peak RSS {run.rss['peak_total_mb']:.0f} MB; "
          f"CPU s per node over the requests {run.rss.get('request_cpu_s')}")  # fmt: skip
    return {
        "object": object_id, "method": method, "method_note": note, "seeds": seeds,
        "steps": steps or "refine node default", "n_candidates": n or "refine node default",
        "pipeline": "ROS 2 graph, one process per node, Fast DDS on loopback; the requests "
                    "one after another through one launched graph",
        "successes": n_ok, "requests": requests,
        "request_total_median_s": round(float(np.median(totals)), 2) if totals else None,
        "request_total_max_s": round(float(max(totals)), 2) if totals else None,
        "budget_request_s": 60.0,
        "within_budget": bool(totals) and all(r["within_budget"] for r in requests),
        "graph_ready_s": round(run.ready_s, 2),
        "rss": run.rss, "budget_rss_mb": 6144, "graph_log": str(log_file),
        "node_exits": run.node_exits,
    }  # fmt: skip


# ----------------------------------------------------------------------------- trials


@dataclass(frozen=True)
class TrialConfig:
    """The sim trial protocol's settings (issue 6 section 6)."""

    objects: tuple[str, ...] = TRIAL_OBJECTS
    trials: int = 10
    methods: tuple[str, ...] = ("ours", "bimangrasp")
    steps: int = 600
    n_candidates: int = 16
    seed: int = 0
    depth_noise_std_m: float = 0.001  # RealSense-like
    extrinsic_error_deg: float = 0.5  # a calibrated camera, a little off
    extrinsic_error_m: float = 0.005
    xy_center: tuple[float, float] = (0.55, 0.0)
    xy_halfwidth: float = 0.05
    checkpoint: str = CHECKPOINT
    torch_threads: int = 2  # per process; with workers > 1 each worker gets 1
    workers: int = 1  # processes, each running whole (object, trial) poses, all methods
    first_trial: int = 0  # trials first_trial .. first_trial + trials - 1 (runs to --merge)
    # close squeeze of the execution (default: ExecutionConfig's; recorded, so runs with
    # another squeeze do not merge)
    squeeze_rad: float = field(default_factory=lambda: _execution_default("squeeze_rad"))


def _execution_default(name: str):
    from bidex_arm_ik.execution import ExecutionConfig

    return getattr(ExecutionConfig(), name)


def trial_pose(asset, cfg: TrialConfig, obj_index: int, trial: int):
    """The random pose of one trial (the same for every method): upright, random yaw, xy
    uniform in the square around the table centre."""
    from bidex_sim_bridge.robot_scene import resting_pose

    rng = np.random.default_rng([cfg.seed, obj_index, trial])
    xy = np.asarray(cfg.xy_center) + rng.uniform(-cfg.xy_halfwidth, cfg.xy_halfwidth, 2)
    yaw = float(rng.uniform(0.0, 2 * math.pi))
    return resting_pose(asset, (float(xy[0]), float(xy[1])), yaw), [float(v) for v in xy], yaw


class TrialRunner:
    """One trial = fresh sim at the trial pose -> perception -> [affordance] -> refine -> IK
    filter -> execution; the stage that failed and why."""

    def __init__(self, cfg: TrialConfig) -> None:
        import torch

        from bidex_arm_ik.execution import ExecutionConfig
        from bidex_arm_ik.reachability import ReachabilityChecker

        torch.set_num_threads(cfg.torch_threads)
        self.cfg = cfg
        self.checker = ReachabilityChecker()
        self.exec_config = ExecutionConfig(squeeze_rad=cfg.squeeze_rad)
        self.model = None
        self.model_error = ""
        self.model_tag = ""  # name:hash of the loaded checkpoint
        if any(_needs_keypoints(m) for m in cfg.methods):
            from bidex_affordance.checkpoint import CheckpointError, load_checkpoint

            path = repo_path(cfg.checkpoint)
            if not path.is_file():
                self.model_error = f"no trained affordance checkpoint at {path}"
            else:
                try:
                    self.model, _, _ = load_checkpoint(path)
                except CheckpointError as exc:
                    self.model_error = str(exc)
                else:
                    from bidex.eval_cmds import file_tag

                    self.model_tag = file_tag(path)

    def run(self, asset, method: str, pose, seed: int) -> dict:
        from bidex_arm_ik.execution import (
            PlanError,
            SimRobot,
            palm_poses_of,
            run_plan,
            select_executable,
        )
        from bidex_perception.cloud import object_cloud
        from bidex_refine.refine import RefineConfig, RefineError, refine_cloud
        from bidex_sim_bridge.robot_sim import RobotSim

        cfg = self.cfg
        out: dict = {"stage": "", "reason": "", "timings": {}}
        t = out["timings"]

        def fail(stage: str, reason: str) -> dict:
            out.update(success=False, stage=stage, reason=f"{stage}: {reason}")
            return out

        with RobotSim(asset, object_pose=pose, depth_noise_std_m=cfg.depth_noise_std_m,
                      extrinsic_error=(cfg.extrinsic_error_deg, cfg.extrinsic_error_m),
                      seed=seed) as sim:  # fmt: skip
            sim.step(int(0.3 / sim.dt))  # let it settle on the table
            t0 = time.perf_counter()
            try:
                rgb, depth = sim.render_rgbd()
                pts, nrm = object_cloud(rgb, depth, sim.camera_info(), sim.camera_extrinsic(),
                                        seed=seed,
                                        arm_q={s: sim.arm_q(s) for s in ("right", "left")})
            except ValueError as exc:
                return fail("perception", str(exc))
            t["perception"] = time.perf_counter() - t0

            first = second = ()
            if _needs_keypoints(method):
                if self.model is None:
                    return fail("affordance", self.model_error)
                import torch

                t0 = time.perf_counter()
                from bidex_affordance.inference import DEFAULT_SELECTION, DEFAULT_TEMPERATURE

                # what the executor asks of the affordance node: one pair per candidate
                pred = self.model.predict_pairs(pts, nrm, cfg.n_candidates, DEFAULT_SELECTION,
                                                DEFAULT_TEMPERATURE,
                                                torch.Generator().manual_seed(seed))  # fmt: skip
                first, second = pred["first_points"], pred["second_points"]
                t["affordance"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            try:
                res = refine_cloud(pts, nrm, first, second,
                                   RefineConfig(method=method, steps=cfg.steps,
                                                n_candidates=cfg.n_candidates, seed=seed))
            except RefineError as exc:
                return fail("refine", str(exc))
            t["refine"] = time.perf_counter() - t0

            t0 = time.perf_counter()  # the ik_filter node: every candidate, in rank order
            reachable, sols, reasons = [], [], Counter()
            for i in range(len(res.grasps)):
                palms = palm_poses_of(res.grasps, i)
                r = self.checker.check_bimanual(palms["right"], palms["left"])
                if r.reachable:
                    reachable.append(i)
                    sols.append(r.q)
                else:
                    reasons[r.reason.split(" (")[0]] += 1
            t["ik"] = time.perf_counter() - t0
            if not reachable:
                top = "; ".join(f"{k} x{v}" for k, v in reasons.most_common(3))
                return fail("ik", f"none of {len(res.grasps)} grasps reachable ({top})")
            out["n_reachable"] = len(reachable)

            t0 = time.perf_counter()  # the executor's choice: arms clear of the sensed cloud
            try:
                k, plan, why = select_executable(res.grasps[reachable], sols, pts,
                                                 self.exec_config)  # fmt: skip
            except PlanError as exc:
                return fail("plan", str(exc))
            t["plan"] = time.perf_counter() - t0
            if k is None:
                return fail("plan", f"none of {len(reachable)} reachable grasps keeps the arms "
                            f"off the object; {why[0]}")  # fmt: skip
            i = reachable[k]
            out["grasp_rank"], out["energy"] = i, float(res.energy[i])

            t0 = time.perf_counter()
            ex = run_plan(SimRobot(sim), plan, self.exec_config)
            t["execute"] = time.perf_counter() - t0
            out["lift_height_m"] = round(float(ex.lift_height_m), 4)
            if not ex.success:
                return fail(f"execute:{ex.failed_phase}", ex.reason)
            out.update(success=True)
            return out


def _needs_keypoints(method: str) -> bool:
    from bidex_refine.methods import METHODS

    return method in METHODS and METHODS[method].init == "keypoints"


_WORKER_RUNNER: TrialRunner | None = None


def _init_trial_worker(cfg: TrialConfig, parent_pid: int) -> None:
    from bidex_common.processes import die_with_parent

    global _WORKER_RUNNER
    die_with_parent(parent_pid)
    _WORKER_RUNNER = TrialRunner(cfg)


def _run_pose(runner: TrialRunner, cfg: TrialConfig, k: int, oid: str,
              trial: int) -> list[dict]:  # fmt: skip
    """Every method on one (object, trial) pose: the paired records."""
    from bidex_common.objects import load_object

    asset = load_object(oid)
    pose, xy, yaw = trial_pose(asset, cfg, k, trial)
    seed = cfg.seed * 100_000 + k * 1000 + trial
    out = []
    for m in cfg.methods:
        if _needs_keypoints(m) and runner.model is None:
            continue  # cannot run at all: reported once in its row, not per trial
        t0 = time.perf_counter()
        rec = runner.run(asset, m, pose, seed)
        rec.update(object=oid, split=asset.split, trial=trial, method=m,
                   xy=[round(v, 4) for v in xy], yaw=round(yaw, 4),
                   wall_s=round(time.perf_counter() - t0, 2))  # fmt: skip
        rec["timings"] = {s: round(v, 3) for s, v in rec["timings"].items()}
        out.append(rec)
    return out


def _pose_in_worker(cfg: TrialConfig, k: int, oid: str, trial: int) -> list[dict]:
    assert _WORKER_RUNNER is not None
    return _run_pose(_WORKER_RUNNER, cfg, k, oid, trial)


def run_trials(cfg: TrialConfig, log=print) -> dict:
    """Every object x trial x method; the results-contract rows plus per-trial records.

    With ``cfg.workers > 1`` the (object, trial) poses are spread over a process pool (one
    torch thread per worker); records come back in the same order as a serial run."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from bidex_refine.methods import METHODS, method_fingerprint

    for m in cfg.methods:
        if m not in METHODS or METHODS[m].init == "poses" or METHODS[m].keypoint_source == "labels":
            raise SystemExit(f"bidex trials: method {m!r} is not served by the graph")
    if cfg.workers > 1:
        cfg = replace(cfg, torch_threads=1)
    runner = TrialRunner(cfg)  # also the model check for the rows
    jobs = [(k, oid, trial) for k, oid in enumerate(cfg.objects)
            for trial in range(cfg.first_trial, cfg.first_trial + cfg.trials)]  # fmt: skip
    t_all = time.perf_counter()

    def report(recs: list[dict]) -> None:
        for rec in recs if log is not None else ():
            log(f"[trials] {rec['object']} trial {rec['trial']} {rec['method']}: "
                f"{'SUCCESS' if rec['success'] else rec['reason'][:150]} "
                f"({rec['wall_s']:.0f} s)")  # fmt: skip

    per_job: list[list[dict]] = []
    if cfg.workers > 1:
        with ProcessPoolExecutor(cfg.workers, mp_context=get_context("spawn"),
                                 initializer=_init_trial_worker,
                                 initargs=(cfg, os.getpid())) as pool:  # fmt: skip
            futures = [pool.submit(_pose_in_worker, cfg, *job) for job in jobs]
            for fut in futures:
                per_job.append(fut.result())
                report(per_job[-1])
    else:
        for job in jobs:
            per_job.append(_run_pose(runner, cfg, *job))
            report(per_job[-1])
    records = [rec for recs in per_job for rec in recs]
    return {
        "pipeline": "in-process: the library functions the graph's nodes call, on an "
                    "in-process RobotSim (perception -> affordance -> refine -> IK filter -> "
                    "execution), not through DDS",
        "config": {**asdict(cfg), "objects": list(cfg.objects), "methods": list(cfg.methods)},
        "method_configs": {m: method_fingerprint(METHODS[m]) for m in cfg.methods},
        # the checkpoint each keypoint method ran with (runs of two checkpoints do not merge)
        "model_sources": {m: runner.model_tag for m in cfg.methods if _needs_keypoints(m)},
        "affordance_model": runner.model_error or "loaded",
        "rows": trial_rows(records, cfg.methods, runner.model_error if runner.model is None
                           else ""),
        "trials": records,
        "wall_s": round(time.perf_counter() - t_all, 1),
    }  # fmt: skip


def trial_rows(records: list[dict], methods: tuple[str, ...], model_error: str = "") -> list[dict]:
    """Results-contract rows ``{method, trials, successes}``, plus failures by stage."""
    rows = []
    for m in methods:
        if _needs_keypoints(m) and model_error:
            rows.append({"method": m, "trials": 0, "successes": 0,
                         "not_run": f"{model_error}: {m} starts from the affordance "
                                    "model's keypoints"})  # fmt: skip
            continue
        mine = [r for r in records if r["method"] == m]
        stages = Counter(r["stage"] for r in mine if not r["success"])
        rows.append({"method": m, "trials": len(mine),
                     "successes": sum(r["success"] for r in mine),
                     "failures_by_stage": dict(sorted(stages.items()))})  # fmt: skip
    return rows


#: config fields that may differ between runs merged into one result (which trials ran, which
#: methods: a method's records may come from another run than another method's)
_MERGE_FREE = {"trials", "first_trial", "workers", "torch_threads", "methods"}


def merge_trial_results(results: list[dict],
                        keep: list[tuple[str, ...] | None] | None = None) -> dict:  # fmt: skip
    """One result from runs of the same protocol over disjoint trial ranges (``--first-trial``)
    or with different methods; ``keep[i]`` (if given) takes only those methods of run ``i``
    (``--merge old.json:bimangrasp new.json``). The configs must agree except in which trials
    and methods ran; a (object, trial, method) twice is an error, and so is a method whose
    configuration (``method_configs``, :func:`~bidex_refine.methods.method_fingerprint`)
    differs between runs. Records sorted by object order, trial, method order."""
    if not results:
        raise ValueError("nothing to merge")
    keep = list(keep or [None] * len(results))
    base = results[0]["config"]
    for r in results[1:]:
        diff = sorted(k for k in set(base) | set(r["config"])
                      if k not in _MERGE_FREE and base.get(k) != r["config"].get(k))  # fmt: skip
        if diff:
            raise ValueError(f"runs differ in {diff}: not the same protocol")
    methods: list[str] = []
    fingerprints: dict[str, str] = {}
    model_sources: dict[str, str] = {}
    records = []
    for r, only in zip(results, keep, strict=True):
        run_methods = [m for m in r["config"]["methods"] if only is None or m in only]
        if only is not None and set(only) - set(run_methods):
            raise ValueError(f"run {r.get('command', '')!r} has no method "
                             f"{sorted(set(only) - set(run_methods))}")  # fmt: skip
        methods += [m for m in run_methods if m not in methods]
        for m, fp in r.get("method_configs", {}).items():
            if m in run_methods and fingerprints.setdefault(m, fp) != fp:
                raise ValueError(f"method {m!r} ran with different configurations")
        for m in run_methods:
            if _needs_keypoints(m):
                src = r.get("model_sources", {}).get(m, "unrecorded")
                if model_sources.setdefault(m, src) != src:
                    raise ValueError(f"method {m!r} ran with different checkpoints "
                                     f"({model_sources[m]} and {src})")  # fmt: skip
        records += [t for t in r["trials"] if t["method"] in run_methods]
    keys = [(t["object"], t["trial"], t["method"]) for t in records]
    if len(set(keys)) != len(keys):
        raise ValueError("a trial appears in more than one run")
    objects = list(base["objects"])
    records.sort(key=lambda t: (objects.index(t["object"]), t["trial"],
                                methods.index(t["method"])))  # fmt: skip
    errors = [r["affordance_model"] for r in results if r["affordance_model"] != "loaded"]
    trials = sorted({t["trial"] for t in records})
    return {
        "pipeline": results[0]["pipeline"],
        "config": {**base, "trials": len(trials), "first_trial": trials[0] if trials else 0,
                   "methods": methods},
        "method_configs": fingerprints,
        "model_sources": model_sources,
        "affordance_model": errors[0] if errors else "loaded",
        "rows": trial_rows(records, tuple(methods), errors[0] if errors else ""),
        "trials": records,
        "wall_s": round(sum(r["wall_s"] for r in results), 1),
        "merged_from": [r.get("command", "") for r in results],
    }  # fmt: skip


def _merge_inputs(specs: list[str]) -> tuple[list[dict], list[tuple[str, ...] | None]]:
    """``PATH`` or ``PATH:METHOD[,METHOD]`` (a path that exists as written is a path)."""
    results, keep = [], []
    for spec in specs:
        path, only = spec, None
        if not Path(spec).exists() and ":" in spec:
            path, methods = spec.rsplit(":", 1)
            only = tuple(m for m in methods.split(",") if m)
        results.append(json.loads(Path(path).read_text()))
        keep.append(only)
    return results, keep


def cmd_trials(args: argparse.Namespace) -> int:
    from bidex.cli import command_line, write_json

    if args.merge:
        try:
            merged = merge_trial_results(*_merge_inputs(args.merge))
        except (OSError, ValueError, KeyError) as exc:
            raise SystemExit(f"bidex trials --merge: {exc}") from None
        for row in merged["rows"]:
            print(f"[trials] {row['method']}: {row['successes']}/{row['trials']}")
        write_json(args.json or "results/sim_trials.json", {"command": command_line(), **merged})
        return 0

    objects = tuple(o for o in args.objects.split(",") if o) if args.objects else (
        QUICK_OBJECTS if args.quick else TRIAL_OBJECTS)  # fmt: skip
    cfg = TrialConfig(
        objects=objects, trials=args.trials if args.trials is not None else (1 if args.quick
                                                                              else 10),
        methods=tuple(m for m in args.methods.split(",") if m),
        steps=args.steps if args.steps is not None else (100 if args.quick else 600),
        n_candidates=args.candidates if args.candidates is not None else (4 if args.quick
                                                                          else 16),
        seed=args.seed, depth_noise_std_m=args.depth_noise,
        extrinsic_error_deg=args.extrinsic_error_deg, extrinsic_error_m=args.extrinsic_error_m,
        checkpoint=args.checkpoint, workers=args.workers, first_trial=args.first_trial,
        **({} if args.squeeze_rad is None else {"squeeze_rad": args.squeeze_rad}),
    )  # fmt: skip
    if (cfg.trials < 1 or cfg.first_trial < 0 or cfg.workers < 1 or cfg.steps < 0
            or cfg.n_candidates < 1 or not cfg.squeeze_rad >= 0):
        raise SystemExit("bidex trials: need --trials >= 1, --first-trial >= 0, --steps >= 0, "
                         "--candidates >= 1, --workers >= 1, --squeeze-rad >= 0")
    from bidex_common.objects import UnknownObjectError, load_object

    for oid in cfg.objects:
        try:
            load_object(oid)
        except UnknownObjectError as exc:
            raise SystemExit(f"bidex trials: {exc}") from None
    print(f"[trials] {len(cfg.objects)} objects x {cfg.trials} trials x methods "
          f"{', '.join(cfg.methods)}; {cfg.n_candidates} candidates x {cfg.steps} steps; "
          f"depth noise {cfg.depth_noise_std_m} m, extrinsic error {cfg.extrinsic_error_deg} deg"
          f" / {cfg.extrinsic_error_m} m")  # fmt: skip
    result = run_trials(cfg)
    for row in result["rows"]:
        if "not_run" in row:
            print(f"[trials] {row['method']}: not run ({row['not_run']})")
            continue
        print(f"[trials] {row['method']}: {row['successes']}/{row['trials']} "
              f"(failures by stage {row['failures_by_stage']})")
    path = args.json or ("out/sim_trials.json" if args.quick else "results/sim_trials.json")
    write_json(path, {"command": command_line(), **result})
    return 0


# ----------------------------------------------------------------------------- placements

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
                   positions=((0.55, 0.0), (0.45, 0.0)), log=print) -> dict:  # fmt: skip
    """Every validated grasp x resting face x yaw x position: IK filter, then execution in
    MuJoCo; counts by outcome (why synthesized grasps do or do not execute)."""
    from scipy.spatial.transform import Rotation

    from bidex_arm_ik.execution import (
        ExecutionConfig,
        PlanError,
        arm_object_clearance,
        execute_on_sim,
        palm_poses_of,
        transform_grasp,
    )
    from bidex_arm_ik.reachability import ReachabilityChecker
    from bidex_common.objects import load_object
    from bidex_sim_bridge.robot_sim import RobotSim

    asset = load_object(object_id)
    grasps = load_valid_grasps(grasp_file, object_id)
    if len(grasps) == 0:
        raise SystemExit(f"bidex placements: no validated grasps in {grasp_file}")
    checker, cfg = ReachabilityChecker(), ExecutionConfig()
    outcomes: Counter = Counter()
    ik_reasons: Counter = Counter()
    by_clearance: dict[str, Counter] = {"arms clear": Counter(),
                                        "an arm link in the object": Counter()}
    successes = []
    t0 = time.perf_counter()
    with RobotSim(asset, seed=0) as sim:
        for face in RESTING_FACES:
            for yaw in np.arange(yaws) * 360.0 / yaws:
                for xy in positions:
                    T = placement_pose(asset, face, float(yaw), xy)
                    gb = transform_grasp(grasps, T)
                    points = np.asarray(asset.points) @ T[:3, :3].T + T[:3, 3]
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
                        clear = arm_object_clearance(plan, points)[0] >= cfg.arm_object_margin_m
                        by_clearance["arms clear" if clear else "an arm link in the object"][
                            "success" if res.success else "failure"] += 1
                        key = "executed: success" if res.success else (
                            "executed: " + res.reason.split(" (")[0].split(" cm")[0])
                        outcomes[_bucket(key)] += 1
                        if res.success:
                            successes.append({"grasp": i, "face": face, "yaw_deg": float(yaw),
                                              "xy": list(xy),
                                              "lift_height_m": round(res.lift_height_m, 4)})
    n = len(grasps) * len(RESTING_FACES) * yaws * len(positions)
    reachable = n - outcomes["ik filter: unreachable"]
    if log is not None:
        log(f"[placements] {object_id}: {len(grasps)} validated grasps x {n // len(grasps)} "
            f"placements = {n}; {reachable} reachable; {outcomes['executed: success']} lifted "
            f"and held")  # fmt: skip
    return {"object": object_id, "grasp_file": str(grasp_file), "n_grasps": len(grasps),
            "faces": list(RESTING_FACES), "yaws": yaws, "positions": [list(p) for p in positions],
            "n_grasp_placements": n, "n_reachable": reachable,
            "n_success": outcomes["executed: success"],
            "outcomes": dict(outcomes.most_common()),
            "ik_rejections": dict(ik_reasons.most_common(12)),
            "executed_by_arm_clearance": {k: dict(v) for k, v in by_clearance.items()},
            "successes": successes,
            "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip


def _bucket(key: str) -> str:
    """Outcome keys without the numbers (``the left arm`` / ``the right arm`` kept)."""
    for stem in ("the object moved", "the object rose only", "the object did not rise",
                 "the object dropped", "the object slid"):
        if stem in key:
            return key.split(stem)[0] + stem
    return key.split(" stopped")[0] + " stopped short" if " stopped " in key else key


def cmd_placements(args: argparse.Namespace) -> int:
    from bidex.cli import command_line, write_json
    from bidex_common.objects import UnknownObjectError, load_object

    try:
        load_object(args.object)
    except UnknownObjectError as exc:
        raise SystemExit(f"bidex placements: {exc}") from None
    if args.yaws < 1:
        raise SystemExit("bidex placements: --yaws must be >= 1")
    result = run_placements(args.object, args.grasps, args.yaws)
    for k, v in result["outcomes"].items():
        print(f"  {v:5d}  {k}")
    print(f"  executed, by the planner's arm-object clearance: "
          f"{result['executed_by_arm_clearance']}")
    write_json(args.json or f"out/placements_{args.object.replace('/', '_')}.json",
               {"command": command_line(), **result})
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register the graph subcommands on the ``bidex`` parser."""
    p = sub.add_parser("placements", help="which validated grasps the arms can execute: every "
                       "grasp x resting face x yaw, IK filter + execution in MuJoCo")
    p.add_argument("--object", required=True, help="library id")
    p.add_argument("--grasps", required=True,
                   help="bidex datagen shard or bidex synth .npz (validated grasps are used)")
    p.add_argument("--yaws", type=int, default=12, help="yaw angles per resting face")
    p.add_argument("--json", metavar="PATH", help="default out/placements_<object>.json")
    p.set_defaults(func=cmd_placements)

    p = sub.add_parser("trials", help="sim trial protocol: objects x trials, ours vs bimangrasp")
    p.add_argument("--objects", help=f"comma-separated ids (default: {','.join(TRIAL_OBJECTS)})")
    p.add_argument("--trials", type=int, help="trials per object (default 10; --quick 1)")
    p.add_argument("--methods", default="ours,bimangrasp")
    p.add_argument("--steps", type=int, help="optimiser steps (default 600; --quick 100)")
    p.add_argument("--candidates", type=int, help="hand pairs (default 16; --quick 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--depth-noise", type=float, default=TrialConfig.depth_noise_std_m,
                   help="depth noise std [m]")
    p.add_argument("--extrinsic-error-deg", type=float, default=TrialConfig.extrinsic_error_deg)
    p.add_argument("--extrinsic-error-m", type=float, default=TrialConfig.extrinsic_error_m)
    p.add_argument("--checkpoint", default=CHECKPOINT, help="affordance checkpoint (ours)")
    p.add_argument("--first-trial", type=int, default=0,
                   help="start at this trial index (split a long protocol into runs)")
    p.add_argument("--merge", nargs="+", metavar="JSON[:METHODS]",
                   help="combine the results of runs over disjoint trials, or of different "
                        "methods, into --json (JSON:m1,m2 takes only those methods of a run)")
    p.add_argument("--squeeze-rad", type=float, default=None,
                   help="close squeeze of the execution [rad] (default: ExecutionConfig's)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes (each takes whole object poses, one torch thread each)")
    p.add_argument("--json", metavar="PATH",
                   help="default results/sim_trials.json (--quick: out/sim_trials.json)")
    p.add_argument("--quick", action="store_true", help="2 objects x 1 trial, tiny budgets")
    p.set_defaults(func=cmd_trials)
