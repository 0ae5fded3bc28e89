"""``bidex trials``: the sim trial protocol of issue 6 section 6, after the paper's real-robot
study.

N objects (seen and unseen) x M trials, each trial a random object pose on the table (upright,
random yaw, +-5 cm around the table centre), a camera with depth noise and an extrinsic
calibration error, and success counted only when every stage passes: perception (an object
cloud from the noisy RGB-D frame and the erroneous extrinsic), the affordance keypoints
(``ours``), refinement, the IK reachability filter (workspace, arm-arm and arm-table
collisions), the executor's choice (the best-ranked reachable grasp whose arm links stay off
the sensed cloud), and execution (collision-free approach -- nothing pushed before the fingers
close -- actuation, lift >= 10 cm and still held after the 2 s hold, from the ground-truth
pose). Methods run on the same poses (paired).

Every trial runs the one grasp pipeline (:func:`bidex.pipeline.run_pipeline`) that the
executor node runs, here on in-process stages (:mod:`bidex.local_stages`) over an in-process
:class:`bidex_sim_bridge.robot_sim.RobotSim`: over DDS each trial would add the sim's real-time
execution (~12 s) and the message transport, not a different computation. ``--through-graph
K`` also sends the first K trials' requests through a launched graph (the same poses, spawned
with ``/sim/spawn_object``, the same seeds) and records both outcomes side by side. The JSON
says which (``pipeline``). Rows follow the project's results contract
(``results/sim_trials.json``: rows ``{method, trials, successes}``) plus the per-stage failure
counts and every trial.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from bidex.graph_bench import CHECKPOINT
from bidex.paths import repo_path
from bidex.tuning import parse_variant
from bidex_refine.defaults import GRAPH_CANDIDATES, GRAPH_STEPS

#: seen (000, 001 instances) and unseen (010) objects of the trial protocol
TRIAL_OBJECTS = ("box/000", "pot/000", "bucket/000", "basin/001", "kettle/000",
                 "bucket/010", "basin/010", "jug/010", "kettle/010")  # fmt: skip
QUICK_OBJECTS = ("box/000", "bucket/010")


@dataclass(frozen=True)
class TrialConfig:
    """The sim trial protocol's settings (issue 6 section 6)."""

    objects: tuple[str, ...] = TRIAL_OBJECTS
    trials: int = 10
    methods: tuple[str, ...] = ("ours", "bimangrasp")
    steps: int = GRAPH_STEPS  # the graph's refine defaults
    n_candidates: int = GRAPH_CANDIDATES
    seed: int = 0
    depth_noise_std_m: float = 0.001  # RealSense-like
    extrinsic_error_deg: float = 0.5  # a calibrated camera, a little off
    extrinsic_error_m: float = 0.005
    xy_center: tuple[float, float] = (0.55, 0.0)
    xy_halfwidth: float = 0.05
    checkpoint: str = CHECKPOINT
    # per process (workers > 1: each gets 1); one, as the refine node: see
    # bidex_refine.refine.DEFAULT_TORCH_THREADS for what two cost when a core is busy
    torch_threads: int = 1
    workers: int = 1  # processes, each running whole (object, trial) poses, all methods
    first_trial: int = 0  # trials first_trial .. first_trial + trials - 1 (runs to --merge)
    # close squeeze of the execution (default: ExecutionConfig's; recorded, so runs with
    # another squeeze do not merge)
    squeeze_rad: float = field(default_factory=lambda: _execution_default("squeeze_rad"))
    # more ExecutionConfig fields set for these trials, (name, value) pairs (tuning runs; the
    # executor node gets the same as parameters through the graph)
    execution: tuple[tuple[str, float], ...] = ()


def _execution_default(name: str):
    from bidex_arm_ik.execution import ExecutionConfig

    return getattr(ExecutionConfig(), name)


def execution_config(cfg: TrialConfig):
    """The ExecutionConfig of ``cfg``'s trials: its squeeze and its ``execution`` overrides
    (an unknown field or a bad value is a ValueError naming it)."""
    from dataclasses import fields

    from bidex_arm_ik.execution import ExecutionConfig

    known = {f.name for f in fields(ExecutionConfig)}
    bad = [name for name, _ in cfg.execution if name not in known]
    if bad:
        raise ValueError(f"unknown ExecutionConfig field(s) {bad}; known: {sorted(known)}")
    return ExecutionConfig(**{"squeeze_rad": cfg.squeeze_rad, **dict(cfg.execution)})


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

        from bidex.pipeline import PipelineConfig
        from bidex_arm_ik.reachability import ReachabilityChecker

        torch.set_num_threads(cfg.torch_threads)
        self.cfg = cfg
        self.checker = ReachabilityChecker()
        self.exec_config = execution_config(cfg)
        self.pipeline_config = PipelineConfig(execution=self.exec_config)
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
        return trial_record(self.pipeline_result(asset, method, pose, seed))

    def pipeline_result(self, asset, method: str, pose, seed: int, execute: bool = True):
        """The in-process pipeline's result of one trial (``execute`` False: it ends after
        the plan, with every refined candidate in ``candidates``)."""
        from bidex.local_stages import (
            LocalReachability,
            LocalRefiner,
            ModelAffordance,
            SimExecution,
            SimScene,
        )
        from bidex.pipeline import GraspRequestSpec, Stages, run_pipeline, run_sync
        from bidex_sim_bridge.robot_sim import RobotSim

        cfg = self.cfg
        spec = GraspRequestSpec(object_id="", method=method, steps=cfg.steps,
                                n_candidates=cfg.n_candidates, seed=seed, execute=execute)
        with RobotSim(asset, object_pose=pose, depth_noise_std_m=cfg.depth_noise_std_m,
                      extrinsic_error=(cfg.extrinsic_error_deg, cfg.extrinsic_error_m),
                      seed=seed) as sim:  # fmt: skip
            sim.step(int(0.3 / sim.dt))  # let it settle on the table
            stages = Stages(SimScene(sim, seed), ModelAffordance(self.model, self.model_error),
                            LocalRefiner(self.checker), LocalReachability(self.checker),
                            SimExecution(sim, self.exec_config))  # fmt: skip
            return run_sync(run_pipeline(spec, stages, self.pipeline_config))


def trial_record(res) -> dict:
    """A trial's record from the pipeline's result (the fields of results/sim_trials.json)."""
    stages = [name for name, _ in res.timings]
    out: dict = {"stage": res.stage, "reason": res.reason, "success": bool(res.success),
                 "timings": {k: v for k, v in res.timings}}
    if "ik" in stages:
        out["n_reachable"] = res.n_reachable
    if res.grasp_rank is not None:
        out["grasp_rank"], out["energy"] = res.grasp_rank, res.energy
    if "execute" in stages:
        out["lift_height_m"] = round(float(res.lift_height_m), 4)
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
        rec.update(object=oid, split=asset.split, trial=trial, method=m, seed=seed,
                   xy=[round(v, 6) for v in xy], yaw=round(yaw, 6),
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
                           else "", cfg.n_candidates),
        "trials": records,
        "wall_s": round(time.perf_counter() - t_all, 1),
    }  # fmt: skip


def graph_stage(answer: dict) -> str:
    """The stage a graph answer ended at, spelled as the trial records spell it ("" on
    success; ``execute:<phase>`` when the execution failed in a phase)."""
    from bidex_arm_ik.execution import PHASES

    if answer.get("success"):
        return ""
    parts = [p.strip() for p in str(answer.get("reason", "")).split(":")]
    if parts[0] == "execute" and len(parts) > 1 and parts[1] in PHASES:
        return f"execute:{parts[1]}"
    return parts[0]


def trials_through_graph(cfg: TrialConfig, records: list[dict], count: int,
                         log=print) -> dict:  # fmt: skip
    """The first ``count`` trials of ``records`` again, through a launched graph: each
    object spawned at its trial pose (``/sim/spawn_object``), then the same request (method,
    budget, seed) to ``/bidex/grasp``; both outcomes side by side.

    The graph's sim has the same depth noise and extrinsic error settings and perception reads
    the (erroneous) reported extrinsic, but its noise is drawn from the sim node's own seed and
    its physics runs in wall time, so a trial's cloud differs in the noise: outcomes agree
    where a trial is decided by more than the noise."""
    from bidex.graph_bench import GraphRequest, requests_through_graph

    chosen = records[:count]
    requests = [GraphRequest(r["object"], r["method"], cfg.steps, cfg.n_candidates,
                             seed=r["seed"], spawn_pose=(r["xy"][0], r["xy"][1], r["yaw"]))
                for r in chosen]  # fmt: skip
    params = {
        "sim": {"depth_noise_std_m": cfg.depth_noise_std_m, "seed": cfg.seed,
                "extrinsic_error_deg": cfg.extrinsic_error_deg,
                "extrinsic_error_m": cfg.extrinsic_error_m, "status_period_s": 0.0},
        "perception": {"extrinsic_source": "topic", "status_period_s": 0.0},
        "affordance": {"checkpoint": str(repo_path(cfg.checkpoint)), "status_period_s": 0.0},
        "executor": {"squeeze_rad": cfg.squeeze_rad, **dict(cfg.execution)},
    }  # fmt: skip
    t0 = time.perf_counter()
    run = requests_through_graph(requests, parameters=params, log=log)
    pairs = []
    for rec, answer in zip(chosen, run.answers, strict=False):
        pairs.append({
            "object": rec["object"], "trial": rec["trial"], "method": rec["method"],
            "seed": rec["seed"],
            "in_process": {"success": rec["success"], "stage": rec["stage"],
                           "reason": rec["reason"][:200]},
            "graph": {"success": bool(answer.get("success")), "stage": graph_stage(answer),
                      "reason": str(answer.get("reason", ""))[:200],
                      "timings": answer.get("timings", {})},
        })  # fmt: skip
    return {
        "pipeline": "ROS 2 graph (bidex launch's nodes over loopback DDS), the trial's object "
                    "spawned at its pose, then /bidex/grasp with the trial's method, budget "
                    "and seed",
        "trials": pairs,
        "agreement": {
            "of": len(pairs),
            "same_success": sum(p["in_process"]["success"] == p["graph"]["success"]
                                for p in pairs),
            "same_stage": sum(p["in_process"]["stage"] == p["graph"]["stage"] for p in pairs),
        },
        "graph_ready_s": round(run.ready_s, 1),
        "node_exits": run.node_exits,
        "wall_s": round(time.perf_counter() - t0, 1),
    }  # fmt: skip


#: failed stages that are the arms' and not the grasp's: no refined grasp reachable, no plan
#: with a clear way to the grasp, an arm blocked on its way to pre-grasp or the approach
ARM_STAGES = ("ik", "plan", "execute:pre-grasp", "execute:approach")


def trial_rows(records: list[dict], methods: tuple[str, ...], model_error: str = "",
               n_candidates: int | None = None) -> list[dict]:  # fmt: skip
    """Results-contract rows ``{method, trials, successes}``, plus failures by stage, the
    arm-related failures and, given ``n_candidates``, the share of refined grasps the IK
    filter rejected (over the trials whose refinement returned grasps)."""
    rows = []
    for m in methods:
        if _needs_keypoints(m) and model_error:
            rows.append({"method": m, "trials": 0, "successes": 0,
                         "not_run": f"{model_error}: {m} starts from the affordance "
                                    "model's keypoints"})  # fmt: skip
            continue
        mine = [r for r in records if r["method"] == m]
        stages = Counter(r["stage"] for r in mine if not r["success"])
        row = {"method": m, "trials": len(mine), "successes": sum(r["success"] for r in mine),
               "failures_by_stage": dict(sorted(stages.items())),
               "arm_failures": sum(stages[s] for s in ARM_STAGES)}  # fmt: skip
        if n_candidates:
            filtered = [r for r in mine if "n_reachable" in r or r["stage"] == "ik"]
            rejected = sum(n_candidates - r.get("n_reachable", 0) for r in filtered)
            row["ik_rejected_share"] = (round(rejected / (n_candidates * len(filtered)), 4)
                                        if filtered else None)  # fmt: skip
        rows.append(row)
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
    # a field a run's config lacks was added later and ran at its default (JSON form)
    def as_json(value):
        return json.loads(json.dumps(value))

    defaults = as_json(asdict(TrialConfig()))
    base = {**defaults, **as_json(results[0]["config"])}
    for r in results[1:]:
        other = {**defaults, **as_json(r["config"])}
        diff = sorted(k for k in set(base) | set(other)
                      if k not in _MERGE_FREE and base.get(k) != other.get(k))  # fmt: skip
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
        "rows": trial_rows(records, tuple(methods), errors[0] if errors else "",
                           base.get("n_candidates")),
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
    from bidex.provenance import write_result

    if args.merge:
        try:
            merged = merge_trial_results(*_merge_inputs(args.merge))
        except (OSError, ValueError, KeyError) as exc:
            raise SystemExit(f"bidex trials --merge: {exc}") from None
        for row in merged["rows"]:
            print(f"[trials] {row['method']}: {row['successes']}/{row['trials']}")
        cfg = TrialConfig(**{k: tuple(v) if isinstance(v, list) else v
                             for k, v in merged["config"].items()
                             if k in TrialConfig.__dataclass_fields__})  # fmt: skip
        write_result(args.json or "results/sim_trials.json", merged, trial_models(cfg))
        return 0

    objects = tuple(o for o in args.objects.split(",") if o) if args.objects else (
        QUICK_OBJECTS if args.quick else TRIAL_OBJECTS)  # fmt: skip
    cfg = TrialConfig(
        objects=objects, trials=args.trials if args.trials is not None else (1 if args.quick
                                                                              else 10),
        methods=tuple(m for m in args.methods.split(",") if m),
        steps=args.steps if args.steps is not None else (100 if args.quick
                                                         else TrialConfig.steps),
        n_candidates=args.candidates if args.candidates is not None else (
            4 if args.quick else TrialConfig.n_candidates),
        seed=args.seed, depth_noise_std_m=args.depth_noise,
        extrinsic_error_deg=args.extrinsic_error_deg, extrinsic_error_m=args.extrinsic_error_m,
        checkpoint=args.checkpoint, workers=args.workers, first_trial=args.first_trial,
        **({} if args.squeeze_rad is None else {"squeeze_rad": args.squeeze_rad}),
        execution=tuple(sorted(parse_variant(":" + (args.execution or ""))[1].items())),
    )  # fmt: skip
    try:
        execution_config(cfg)
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"bidex trials: --execution: {exc}") from None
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
    if args.through_graph < 0:
        raise SystemExit("bidex trials: --through-graph must be >= 0")
    result = run_trials(cfg)
    if args.through_graph:
        result["through_graph"] = trials_through_graph(cfg, result["trials"],
                                                       args.through_graph)  # fmt: skip
        a = result["through_graph"]["agreement"]
        print(f"[trials] through the graph: {a['same_success']}/{a['of']} same outcome, "
              f"{a['same_stage']}/{a['of']} ended at the same stage")  # fmt: skip
    for row in result["rows"]:
        if "not_run" in row:
            print(f"[trials] {row['method']}: not run ({row['not_run']})")
            continue
        print(f"[trials] {row['method']}: {row['successes']}/{row['trials']} "
              f"(failures by stage {row['failures_by_stage']})")
    path = args.json or ("out/sim_trials.json" if args.quick else "results/sim_trials.json")
    write_result(path, result, trial_models(cfg))
    return 0


def trial_models(cfg: TrialConfig) -> list[str]:
    """The model files the trial methods read: the affordance checkpoint, the grasp prior of
    the grasp-ready start, the arms' reachability field (for the provenance block)."""
    from bidex_affordance.defaults import GRASP_PRIOR
    from bidex_arm_ik.reach_field import REACH_FIELD
    from bidex_refine.methods import METHODS

    used = [METHODS[m] for m in cfg.methods if m in METHODS]
    out = [cfg.checkpoint] if any(m.init == "keypoints" for m in used) else []
    if any(m.init == "keypoints" and m.init_config.start == "prior" for m in used):
        out.append(GRASP_PRIOR)
    if any(m.reach is not None for m in used):
        out.append(REACH_FIELD)
    return out



def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("trials", help="sim trial protocol: objects x trials, ours vs bimangrasp")
    p.add_argument("--objects", help=f"comma-separated ids (default: {','.join(TRIAL_OBJECTS)})")
    p.add_argument("--trials", type=int, help="trials per object (default 10; --quick 1)")
    p.add_argument("--methods", default="ours,bimangrasp")
    p.add_argument("--steps", type=int,
                   help=f"optimiser steps (default {TrialConfig.steps}; --quick 100)")
    p.add_argument("--candidates", type=int,
                   help=f"hand pairs (default {TrialConfig.n_candidates}; --quick 4)")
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
    p.add_argument("--execution", metavar="FIELD=VALUE,...",
                   help="more ExecutionConfig fields for these trials (e.g. palm_squeeze_m=0.01); "
                        "recorded, so runs with other values do not merge")  # fmt: skip
    p.add_argument("--squeeze-rad", type=float, default=None,
                   help="close squeeze of the execution [rad] (default: ExecutionConfig's)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes (each takes whole object poses, one torch thread each)")
    p.add_argument("--json", metavar="PATH",
                   help="default results/sim_trials.json (--quick: out/sim_trials.json)")
    p.add_argument("--quick", action="store_true", help="2 objects x 1 trial, tiny budgets")
    p.add_argument("--through-graph", type=int, default=0, metavar="K",
                   help="also send the first K trials through a launched graph (spawned at "
                        "their poses, the same requests and seeds) and record both outcomes")
    p.set_defaults(func=cmd_trials)
