"""``bidex bench graph``: grasp requests through one launched graph, latency per step.

It launches the whole graph (:data:`bidex.launcher.DEFAULT_NODES`, real processes, real DDS
on loopback, a domain of its own), asks the executor for one grasp per seed (``/bidex/grasp``
with execute) through :class:`bidex.client.BidexClient` in a client process, and reports the
latency of every step (spawn, perception, affordance, refine, ik, the five execution phases,
total) as the executor measured it, the client's wall time, the graph's start-up time and the
peak RSS of all its processes together (:mod:`bidex.rss`; the project's budgets: <= 60 s per
request, <= 6 GiB RSS). :func:`requests_through_graph` is also what ``bidex trials
--through-graph`` and the lift test send their requests through.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bidex.paths import ROOT, repo_path
from bidex.rss import RssSampler
from bidex_affordance.defaults import AFFORDANCE_CHECKPOINT

#: the demo's grasp request (`make demo`, `bidex bench graph`): a seen instance, a seed and the
#: method with the arms in generation, which lifted the demo's seed through the graph
#: (results/bench_graph_ours_reach.json: 6 of seeds 0-9, seed 0 among them; the paper's start,
#: ours-ray, 6 of 10 without seed 0, results/bench_graph.json) and most often in the trials
#: (results/sim_trials.json)
DEMO_OBJECT = "bucket/000"
DEMO_SEED = 0
DEMO_METHOD = "ours-reach"
#: the affordance checkpoint the graph (config/graph.yaml) and the trials load
CHECKPOINT = AFFORDANCE_CHECKPOINT
IDLE_S = 20.0  # bench graph: the idle window measured before the first request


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
    # spawn object_id resting at (x, y) turned by yaw first, then grasp what is on the table
    spawn_pose: tuple[float, float, float] | None = None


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
    # share of one core per node over an idle window before the first request (empty: none)
    idle_cpu_share: dict[str, float] = field(default_factory=dict)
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
    if req.spawn_pose is not None:
        argv.append("pose=" + ",".join(f"{v:.6f}" for v in req.spawn_pose))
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
                           until: Callable[[dict], bool] | None = None,
                           idle_s: float = 0.0) -> GraphRun:  # fmt: skip
    """Launch the whole graph once, send the grasp requests one after another from client
    processes, shut down. ``log_file``: every (prefixed) output line of every node goes there
    too. ``until(answer)`` true: send no further request (fewer answers than requests).
    ``idle_s`` > 0: first measure each node's CPU share over that long with nothing
    requested."""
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
        idle = rss.idle_share(idle_s) if idle_s > 0 else {}
        if idle and log is not None:
            log(f"[graph] idle CPU share per node over {idle_s:.0f} s: {idle}")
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
                       during, idle_cpu_share=idle)  # fmt: skip
    finally:
        rss.stop()
        graph.shutdown()
        if fh is not None:
            fh.close()
    run.exits_after = exits[len(during):]
    return run


def choose_method(method: str, checkpoint: str | os.PathLike = CHECKPOINT,
                  log=print, prior: str | os.PathLike | None = None,
                  reach_field: str | os.PathLike | None = None) -> tuple[str, str]:  # fmt: skip
    """(method to run, note): a method whose model files are missing falls back to the nearest
    one that can run, saying so -- without the affordance checkpoint to ``bimangrasp``
    (random starts), without the reachability field from ``ours-reach`` to ``ours``, without
    the grasp prior from the grasp-ready start to the paper's ray start (``ours-ray``)."""
    from bidex_affordance.defaults import GRASP_PRIOR
    from bidex_arm_ik.reach_field import REACH_FIELD
    from bidex_refine.methods import METHODS

    def fall_back(to: str, why: str) -> tuple[str, str]:
        note = f"{why}: method {method} needs it; falling back to {to}"
        if log is not None:
            log(f"[graph] NOTE: {note}")
        return to, note

    m = METHODS.get(method)
    if m is None or m.init != "keypoints":
        return method, ""
    path = repo_path(checkpoint)
    if not path.is_file():
        return fall_back("bimangrasp",
                         f"no trained affordance checkpoint at {path} (`bidex datagen` then "
                         "`bidex train` make one)")  # fmt: skip
    field_path = repo_path(reach_field or REACH_FIELD)
    if m.reach is not None and not field_path.is_file():
        return fall_back("ours", f"no reachability field at {field_path} (`bidex train "
                         "--model reach` makes one)")  # fmt: skip
    prior_path = repo_path(prior or GRASP_PRIOR)
    if m.init_config.start == "prior" and not prior_path.is_file():
        return fall_back("ours-ray", f"no grasp prior at {prior_path} (`bidex train --model "
                         "prior` makes one)")  # fmt: skip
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
    method, note = choose_method(getattr(args, "graph_method", None) or DEMO_METHOD)
    steps, n = (50, 4) if quick else (0, 0)  # 0 = the refine node's defaults (graph.yaml)
    log_file = Path("out") / "bench_graph.log"
    idle_s = getattr(args, "idle_s", None)
    idle_s = (0.0 if quick else IDLE_S) if idle_s is None else max(0.0, float(idle_s))
    run = requests_through_graph(
        [GraphRequest(object_id, method, steps, n, seed=s) for s in seeds], log_file=log_file,
        idle_s=idle_s)  # fmt: skip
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
        "rss": run.rss, "budget_rss_mb": 6144,
        "idle_s": idle_s, "idle_cpu_share": run.idle_cpu_share,
        "idle_cpu_share_total": round(sum(run.idle_cpu_share.values()), 3),
        "graph_log": str(log_file),
        "node_exits": run.node_exits,
    }  # fmt: skip

