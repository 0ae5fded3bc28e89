"""``bidex eval table1 | steps | table3``: the paper's refinement tables from one record store.

All three commands share ``<results>/eval_records.json``: one record per (method, object,
budget), computed by :func:`bidex_affordance.evaluation.run_object` (one optimisation per
method and object with snapshots at every budget). A command runs only the records it lacks,
saves after every object (an interrupted run resumes), then prints and writes its table.
A record is reused only while what produced it is unchanged: it carries the method's
configuration hash (``method_config``), its start source (``source``: the checkpoint's name
and hash, or ``labels``), a ``fingerprint`` of the code that computes records
(:func:`record_code`), the validation protocol's version, the full checkpoint sha256 and the
dataset manifest's sha256, and the hash of the object's collision parts (``parts``,
``ObjectAsset.parts_hash``). A change to any of them makes the record stale, and it is run
again.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from bidex.paths import ROOT, repo_path
from bidex.provenance import command_line, files_sha256, protocol_version, sha256_file, write_result
from bidex_affordance.defaults import DDPM_CHECKPOINT, GRASP_PRIOR, JOINT_CHECKPOINT

# The paper's Table I (its Isaac Gym validator, 1,024 candidates per object).
PAPER_TABLE1 = {  # method: (seen, unseen, lamp, basket, steps)
    "uni2bim": (4.7, 4.3, None, None, "10K"),
    "bimangrasp": (14.5, 13.9, 14.8, 18.6, "10K"),
    "ddpm": (15.8, 12.5, 11.3, 15.9, "1K"),
    "ours-joint": (16.1, 17.6, None, None, "1K"),
    "ours-uni": (35.7, 34.7, None, None, "1K"),
    "ours": (36.9, 35.9, 35.8, 39.5, "1K"),
}
PAPER_TABLE3 = {"bimangrasp": 13.9, "ours": 35.9, "oracle": 37.4}
PAPER_FAILURE_RATIO = {"wrong_region": 2, "collision": 3, "slip": 5}
BASELINES = ("bimangrasp", "uni2bim")
TABLE1_METHODS = ("uni2bim", "bimangrasp", "ddpm", "ours-joint", "ours-uni", "ours",
                  "ours-ray")
GROUPS = ("seen", "unseen", "lamp", "basket")  # Table I columns
#: the modules that turn a method configuration into an evaluation record; every project file
#: they import (bidex.code_closure: energy, optimiser, starts, hands, objects, validator,
#: labels, the DDPM sampler) is part of a record's fingerprint
RECORD_ROOTS = ("bidex_affordance/evaluation.py", "bidex_baselines/ddpm.py")


@functools.cache
def record_code() -> tuple[str, ...]:
    """The source files whose code can change an evaluation record: records are stale once
    any of them changes."""
    from bidex.code_closure import imported_files

    return imported_files(RECORD_ROOTS)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--joint-checkpoint", default=JOINT_CHECKPOINT, type=repo_path,
                   help="joint-ablation checkpoint for ours-joint")  # fmt: skip
    p.add_argument("--ddpm-checkpoint", default=DDPM_CHECKPOINT, type=repo_path,
                   help="DDPM prior for ddpm")
    p.add_argument("--prior", default=GRASP_PRIOR, type=repo_path,
                   help="grasp prior of the keypoint methods' grasp-ready start "
                        "(bidex train --model prior)")  # fmt: skip
    p.add_argument("--methods", help="comma-separated subset of the table's methods")
    p.add_argument("--temperature", type=float, default=None,
                   help="softmax temperature of the model methods' keypoint sampling "
                        "(default: the model's DEFAULT_TEMPERATURE, 0.05; not the optimiser's); "
                        "its records are tagged with it, never mixed with the default's: give "
                        "them their own --results")  # fmt: skip
    p.add_argument("--candidates", type=int, default=10, help="pairs per object and method")
    p.add_argument("--per-category", type=int, default=1,
                   help="seen/unseen instances per category (novel: 4 per category)")  # fmt: skip
    p.add_argument("--splits", default="seen,unseen,novel",
                   help="table1/steps/table3: the splits to draw objects from; labels: the "
                        "splits to score (table2 always scores unseen and novel)")  # fmt: skip
    p.add_argument("--objects", nargs="+", help="explicit object ids (instead of --splits)")
    p.add_argument("--set", default="library", choices=("library", "real"),
                   help="the object set --splits draws from (bidex objects --set); give the "
                        "real set its own --results")  # fmt: skip
    p.add_argument("--threads", type=int, default=1,
                   help="torch and rollout threads (one per process: run one process per "
                        "core, they share the record store)")  # fmt: skip
    p.add_argument("--baseline-steps", type=int, default=10000,
                   help="largest budget for bimangrasp/uni2bim (the paper: 10K)")  # fmt: skip
    p.add_argument("--results", default=None, help="folder (default results/, --quick out/)")
    p.add_argument("--no-run", action="store_true",
                   help="only tabulate the stored records: run nothing, list what is missing "
                        "(e.g. baselines at 10K on some splits only)")  # fmt: skip


def file_tag(path: str | Path) -> str:
    """``name:hash`` of a checkpoint file: what a result was computed with."""
    return f"{Path(path).name}:{sha256_file(path)[:12]}"


def record_fingerprint(code_sha: str, protocol: str, source_sha: str | None,
                       manifest_sha: str | None) -> str:  # fmt: skip
    """The hash a current record carries beside its method config: of the record code
    (:func:`bidex.provenance.files_sha256` over :func:`record_code`), the validation protocol's
    version, the start source's checkpoint sha256 and the dataset manifest's sha256."""
    text = json.dumps([code_sha, protocol, source_sha, manifest_sha])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _objects(args: argparse.Namespace) -> list[tuple[str, str]]:
    """(object id, split) in a balanced order: instance r of every category, r = 0, 1, ..."""
    from bidex_common.objects import list_objects

    infos = list_objects(None, object_set=getattr(args, "set", "library"))
    if args.objects:
        split_of = {i.id: i.split for i in list_objects(None, object_set="all")}
        unknown = [o for o in args.objects if o not in split_of]
        if unknown:
            raise SystemExit(f"error: unknown object ids {unknown} (see bidex objects)")
        return [(o, split_of[o]) for o in args.objects]
    wanted = args.splits.split(",")
    chosen: list[tuple[str, str]] = []
    for split in ("seen", "unseen", "novel"):
        if split not in wanted:
            continue
        per_cat = 4 if split == "novel" else args.per_category
        if args.quick:
            per_cat = 1
        cats = sorted({i.category for i in infos if i.split == split})
        if args.quick:
            cats = cats[:1]
        for r in range(per_cat):
            for c in cats:
                ids = [i.id for i in infos if i.split == split and i.category == c]
                if r < len(ids):
                    chosen.append((ids[r], split))
    return chosen


def _sources(args: argparse.Namespace, methods: tuple[str, ...], object_ids: list[str]):
    """Load what the requested methods need; returns (InitSources, {source: tag},
    {source: checkpoint path})."""
    from bidex.affordance_cmds import DEFAULT_CHECKPOINT
    from bidex_affordance.checkpoint import load_checkpoint
    from bidex_affordance.evaluation import InitSources, load_label_pairs
    from bidex_refine.methods import get_method

    sources, tags, files = InitSources(), {}, {}
    if args.temperature is not None:
        if not (math.isfinite(args.temperature) and args.temperature > 0):
            raise SystemExit("error: --temperature must be positive and finite, "
                             f"got {args.temperature}")
        sources.temperature = args.temperature
    needs = {get_method(m).keypoint_source or get_method(m).init for m in methods}
    if "model" in needs:
        path = Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
        if path.exists():
            sources.model = load_checkpoint(path)[0]
            tags["model"], files["model"] = file_tag(path), path
    if "joint-model" in needs and Path(args.joint_checkpoint).exists():
        sources.joint_model = load_checkpoint(args.joint_checkpoint)[0]
        tags["joint-model"] = file_tag(args.joint_checkpoint)
        files["joint-model"] = Path(args.joint_checkpoint)
    if "poses" in needs and Path(args.ddpm_checkpoint).exists():
        from bidex_baselines.ddpm import load_ddpm

        sources.ddpm = load_ddpm(args.ddpm_checkpoint)[0]
        tags["poses"], files["poses"] = file_tag(args.ddpm_checkpoint), Path(args.ddpm_checkpoint)
    # the labels start `oracle`, and every keypoint method's failures need them: the
    # wrong-region test compares its start keypoints with the labelled pairs (a run without
    # them would record no wrong-region failures at all)
    if needs & {"model", "joint-model", "labels"}:
        try:
            sources.labels = load_label_pairs(args.data, object_ids)
        except ValueError as exc:  # an unreadable shard: say which
            raise SystemExit(f"error: {exc}") from None
        stale = labels_on_another_cloud(args.data, sorted(sources.labels))
        if stale:
            # their keypoint indices point at other points of today's cloud: an oracle on them
            # starts off its labels, and failures would be classed against wrong regions
            print(f"note: labels of {', '.join(stale)} were made on another sampling of the "
                  "object's cloud and are not used (relabel them: bidex validate --dataset "
                  f"{args.data} --objects {' '.join(stale)})", file=sys.stderr)  # fmt: skip
            for oid in stale:
                del sources.labels[oid]
        tags["labels"] = "labels"
    if any(uses_prior(m) for m in methods) and Path(args.prior).exists():
        from bidex_refine.grasp_prior import GraspPrior

        try:
            sources.prior = GraspPrior.load(args.prior)
        except ValueError as exc:
            raise SystemExit(f"error: {exc}") from None
        tags["prior"], files["prior"] = file_tag(args.prior), Path(args.prior)
    return sources, tags, files


def labels_on_another_cloud(data: str | Path, object_ids: list[str]) -> list[str]:
    """The objects whose shard labels index another point cloud than the one sampled now
    (their header's points hash differs; see bidex_affordance.datagen.points_fingerprint)."""
    from bidex_affordance.datagen import points_fingerprint, read_shard_labels, shard_path
    from bidex_common.objects import load_object

    stale = []
    for oid in object_ids:
        header = read_shard_labels(shard_path(Path(data), oid))[0]
        stored = header.get("points_hash")
        if stored is not None and stored != points_fingerprint(load_object(oid).points):
            stale.append(oid)
    return stale


def uses_prior(method: str) -> bool:
    from bidex_refine.methods import get_method

    m = get_method(method)
    return m.init == "keypoints" and m.init_config.start == "prior"


def _untrained_sources(sources, methods: tuple[str, ...]):
    """--quick without trained models: untrained networks of the shipped architectures, so
    the whole path runs end to end in the test suite (the numbers then mean nothing)."""
    from bidex_affordance.model import AffordanceConfig, AffordanceNet

    if sources.model is None:
        sources.model = AffordanceNet(AffordanceConfig())
    if sources.joint_model is None and "ours-joint" in methods:
        sources.joint_model = AffordanceNet(AffordanceConfig(mode="joint"))
    if sources.ddpm is None and "ddpm" in methods:
        from bidex_baselines.ddpm import DDPMConfig, GraspDiffusion

        sources.ddpm = GraspDiffusion(DDPMConfig())
    return sources


@dataclass
class Collected:
    """What :func:`collect` found: the current records of the chosen objects, the methods it
    skipped (and why), the results folder, and the checkpoints and dataset manifest read."""

    records: list[dict]
    skipped: dict[str, str]
    results: Path
    checkpoints: list[Path] = field(default_factory=list)
    data_manifest: Path | None = None


def collect(args: argparse.Namespace, methods: tuple[str, ...], budgets: dict[str, tuple]
            ) -> Collected:  # fmt: skip
    """Records for ``methods`` on the chosen objects (running what is missing)."""
    from tqdm import tqdm

    from bidex_affordance.evaluation import EvalSettings, run_object
    from bidex_common.objects import load_object
    from bidex_refine.methods import get_method, method_fingerprint

    results = Path(args.results or ("out/eval_quick" if args.quick else "results"))
    store = results / "eval_records.json"
    records: list[dict] = json.loads(store.read_text())["records"] if store.exists() else []
    objects = _objects(args)
    sources, tags, files = _sources(args, methods, [o for o, _ in objects])
    if args.quick:
        sources = _untrained_sources(sources, methods)
        tags = {k: "untrained" for k in ("model", "joint-model", "poses")} | tags
    if args.temperature is not None:  # another start distribution: records of its own
        for key in ("model", "joint-model"):
            tags[key] = f"{tags.get(key, '')}@T{sources.temperature!r}"
    settings = EvalSettings(candidates=2 if args.quick else args.candidates,
                            threads=args.threads)  # fmt: skip
    # what a current record of each method carries: its init source, its config hash and the
    # fingerprint of the code, protocol, checkpoint and labels that computed it
    code_sha, protocol = files_sha256(record_code()), protocol_version()
    manifest = Path(args.data) / "manifest.json"
    manifest_sha = sha256_file(manifest) if "labels" in tags and manifest.is_file() else None
    checksums = {key: sha256_file(path) for key, path in files.items()}
    stamp = {}
    for method in methods:
        m = get_method(method)
        source = m.keypoint_source or m.init
        labels_sha = manifest_sha if source in ("model", "joint-model", "labels") else None
        source_sha, tag = checksums.get(source), tags.get(source, "")
        if uses_prior(method):  # the start also depends on the prior it retrieves from
            source_sha = f"{source_sha}+{checksums.get('prior')}"
            tag = f"{tag}+{tags.get('prior', '')}"
        stamp[method] = (tag, method_fingerprint(m),
                         record_fingerprint(code_sha, protocol, source_sha, labels_sha))

    @functools.cache
    def parts_of(oid: str) -> str:
        # the collision parts the record's grasps were refined and judged on: an object
        # decomposed again (same code, new parts file) makes its records stale
        return load_object(oid).parts_hash

    def current(r: dict) -> bool:
        return ((r.get("source"), r.get("method_config"), r.get("fingerprint"))
                == stamp[r["method"]] and r.get("parts") == parts_of(r["object"]))  # fmt: skip

    skipped: dict[str, str] = {}
    runnable = []
    for method in methods:
        why = sources.missing(method)
        if why:
            skipped[method] = why
        else:
            runnable.append(method)
    todo = []
    # object by object, every method on it: a run stopped part-way leaves whole objects done,
    # which tabulate together (a method-major order would leave some methods on no object)
    for oid, split in objects:
        for method in runnable:
            if get_method(method).keypoint_source == "labels" and oid not in sources.labels:
                skipped.setdefault(method, "")
                skipped[method] += f"{oid}: no labels; "
                continue
            have = {r["steps"] for r in records
                    if r["method"] == method and r["object"] == oid and current(r)
                    and r["n"] == settings.candidates and r["seed"] == settings.seed}  # fmt: skip
            if not set(budgets[method]) <= have:
                todo.append((method, oid, split))
    if getattr(args, "no_run", False) and todo:
        missing: dict[str, list[str]] = {}
        for method, oid, _ in todo:
            missing.setdefault(method, []).append(oid)
        for method, oids in missing.items():
            # what is left, from the stored runs: a run's cost is about its record at the
            # largest budget (the whole optimisation and that budget's validation)
            costs = [r["cpu_s"] for r in records
                     if r["method"] == method and r["steps"] == max(budgets[method])
                     and current(r) and r["n"] == settings.candidates]  # fmt: skip
            left = (f"about {len(oids) * sum(costs) / len(costs) / 60:.0f} CPU-min left at "
                    f"the mean of {len(costs)} stored runs" if costs else "no stored run to "
                    "estimate the time from")  # fmt: skip
            skipped[method] = (skipped.get(method, "") + f"--no-run: {len(oids)} objects lack "
                               f"some budgets of {budgets[method]} ({', '.join(oids)}; "
                               f"{left}); ")  # fmt: skip
        todo = []
    t0 = time.perf_counter()
    for method, oid, split in tqdm(todo, desc="eval", unit="run"):
        asset = load_object(oid)
        new = run_object(method, asset, budgets[method], settings, sources, split)
        tag, config, fingerprint = stamp[method]
        records = _store_records(store, [dict(r, source=tag, method_config=config,
                                              fingerprint=fingerprint, parts=asset.parts_hash)
                                         for r in new])  # fmt: skip
    print(f"{len(todo)} method x object runs in {time.perf_counter() - t0:.0f} s "
          f"({len(records)} records in {store})")  # fmt: skip
    for method, why in skipped.items():
        print(f"note: {method}: {why}")
    wanted = {o for o, _ in objects}
    keep = [r for r in records
            if r["object"] in wanted and r["method"] in stamp and current(r)]  # fmt: skip
    return Collected(keep, skipped, results, sorted(set(files.values())),
                     manifest if manifest_sha else None)  # fmt: skip


def _store_records(store: Path, new: list[dict]) -> list[dict]:
    """Merge ``new`` into the store under a file lock, re-reading it first, so several eval
    processes (e.g. one per core, different methods) can share one store."""
    import fcntl

    store.parent.mkdir(parents=True, exist_ok=True)
    with open(store.with_name(store.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        old = json.loads(store.read_text())["records"] if store.exists() else []
        replaced = {(r["method"], r["object"]) for r in new}
        records = [r for r in old if (r["method"], r["object"]) not in replaced] + new
        write_result(store, {"records": records})
    return records


def _group_of(record: dict) -> str:
    return record["category"] if record["split"] == "novel" else record["split"]


def _groups(records: list[dict]) -> tuple[str, ...]:
    """Table I's columns: seen, unseen and one per novel category evaluated, the paper's
    (lamp, basket) first."""
    present = {_group_of(r) for r in records}
    novel = [g for g in GROUPS[2:] if g in present] + sorted(present - set(GROUPS))
    return GROUPS[:2] + tuple(novel)


def _rate(records: list[dict], method: str, steps: int, group: str) -> dict | None:
    from bidex_affordance.evaluation import aggregate

    rows = [r for r in records if _group_of(r) == group]
    return aggregate(rows, method, steps)


def _cell(agg: dict | None) -> str:
    if agg is None:
        return "—"
    return f"{100 * agg['success_rate']:.1f} ({agg['n_success']}/{agg['n']})"


def _budgets(args: argparse.Namespace, baseline: bool, include_small: bool = True) -> tuple:
    if args.quick:
        return (5, 20) if baseline else (5, 10)
    if baseline:
        full = (10, 100, 1000, 10000) if include_small else (1000, 10000)
        return tuple(b for b in full if b <= args.baseline_steps) or (args.baseline_steps,)
    return (10, 100, 1000)


def _methods(args: argparse.Namespace, default: tuple[str, ...]) -> tuple[str, ...]:
    from bidex_refine.methods import get_method

    methods = tuple(args.methods.split(",")) if args.methods else default
    for m in methods:
        get_method(m)  # unknown -> KeyError with the list
    return methods


def cmd_table1(args: argparse.Namespace) -> int:
    methods = _methods(args, TABLE1_METHODS)
    budgets = {m: _budgets(args, m in BASELINES) for m in methods}
    got = collect(args, methods, budgets)
    records = got.records
    groups = _groups(records)
    header = "| method | steps | " + " | ".join(groups) + " | diversity (m) | paper (s/u/l/b) |"
    rows, lines = [], [header, "|---" * (len(groups) + 4) + "|"]
    for method in methods:
        main = budgets[method][-1]
        # baselines: their own 10K budget and the 1K budget of the keypoint methods
        shown = [main] + [b for b in budgets[method][:-1] if method in BASELINES and b == 1000]
        for steps in shown:
            cells = {g: _rate(records, method, steps, g) for g in groups}
            div = [c["diversity_m"] for c in cells.values() if c]
            paper = PAPER_TABLE1.get(method)
            paper_s = (" / ".join("—" if v is None else f"{v}" for v in paper[:4]) + f" @{paper[4]}"
                       if paper else "—")  # fmt: skip
            rows.append({"method": method, "steps": steps,
                         "groups": {g: c for g, c in cells.items()}, "paper": paper})  # fmt: skip
            div_s = f"{sum(div) / len(div):.3f}" if div else "—"
            cells_s = " | ".join(_cell(cells[g]) for g in groups)
            lines.append(f"| {method} | {steps} | {cells_s} | {div_s} | {paper_s} |")
    shown = [(r["method"], r["steps"]) for r in rows]
    categories = by_category(records, shown)
    lines += ["", "| category | split | objects | " + " | ".join(f"{m}@{s}" for m, s in shown)
              + " | commonest failures of ours |", "|---" * (len(shown) + 4) + "|"]
    for c in categories:
        cells_s = " | ".join(_cell(c["methods"].get(f"{m}@{s}")) for m, s in shown)
        why = ", ".join(f"{k} {v}" for k, v in c["ours_failures"].items()) or "—"
        lines.append(f"| {c['category']} | {c['split']} | {c['n_objects']} | {cells_s} | {why} |")
    return _write_table(args, got, "table1", rows, lines, {"categories": categories})


def by_category(records: list[dict], shown: list[tuple[str, int]]) -> list[dict]:
    """Per object category (and split): each (method, steps)'s pooled success and the three
    commonest verdicts of ours' failures (validator reasons; ``slip:*`` counted together)."""
    from collections import Counter

    from bidex_affordance.evaluation import aggregate

    out = []
    order = ("seen", "unseen", "novel")
    for split, category in sorted({(r["split"], r["category"]) for r in records},
                                  key=lambda sc: (order.index(sc[0]), sc[1])):  # fmt: skip
        mine = [r for r in records if r["split"] == split and r["category"] == category]
        cells = {f"{m}@{s}": aggregate(mine, m, s) for m, s in shown}
        main = max((s for m, s in shown if m == "ours"), default=None)
        failures: Counter = Counter()
        for r in mine:
            if r["method"] == "ours" and r["steps"] == main:
                for reason, count in r.get("reasons", {}).items():
                    failures[reason.split(":")[0]] += count
        out.append({"category": category, "split": split,
                    "n_objects": len({r["object"] for r in mine}),
                    "methods": {k: v for k, v in cells.items() if v},
                    "ours_failures": dict(failures.most_common(3))})  # fmt: skip
    return out


def cmd_steps(args: argparse.Namespace) -> int:
    methods = _methods(args, ("bimangrasp", "ours"))
    budgets = {m: _budgets(args, m in BASELINES) for m in methods}
    got = collect(args, methods, budgets)
    records, results = got.records, got.results
    rows = []
    for method in methods:
        for steps in budgets[method]:
            agg = _rate(records, method, steps, "unseen") or _rate(records, method, steps, "seen")
            if agg:
                rows.append(agg)
    lines = ["| method | steps | success | diversity (m) |", "|---|---|---|---|"]
    lines += [f"| {r['method']} | {r['steps']} | {_cell(r)} | {r['diversity_m']:.3f} |"
              for r in rows]  # fmt: skip
    from bidex.bench import plot_success_vs_steps

    png = results / "steps.png"
    plot_success_vs_steps(rows, png, "success vs steps (Fig. 3, MuJoCo protocol)")
    try:  # repository-relative where it can be: the report links it from docs/
        plot = png.resolve().relative_to(ROOT).as_posix()
    except ValueError:
        plot = str(png)
    return _write_table(args, got, "steps", rows, lines, {"plot": plot})


def cmd_table3(args: argparse.Namespace) -> int:
    methods = _methods(args, ("bimangrasp", "ours", "ours-ray", "oracle", "oracle-ray"))
    budgets = {m: _budgets(args, m in BASELINES, include_small=False) for m in methods}
    got = collect(args, methods, budgets)
    records = got.records
    from bidex_affordance.evaluation import FAILURE_MODES, aggregate

    rows, lines = [], ["| method | steps | success (unseen) | paper |", "|---|---|---|---|"]
    for method in methods:
        steps = budgets[method][-1]
        # Table III is on unseen instances; a --quick or --objects run without any falls back
        # to all evaluated objects (the JSON says which).
        pool = [r for r in records if r["split"] == "unseen"] or records
        agg = aggregate(pool, method, steps)
        rows.append({"method": method, "steps": steps, "unseen": agg,
                     "paper": PAPER_TABLE3.get(method)})  # fmt: skip
        lines.append(f"| {method} | {steps} | {_cell(agg)} | {PAPER_TABLE3.get(method, '—')} |")
    ours = next((r["unseen"] for r in rows if r["method"] == "ours" and r["unseen"]), None)
    modes = ours.get("failure_modes") if ours else None
    if modes:
        total = sum(modes.values()) or 1
        lines += ["", "| failure mode of ours | count | share | paper share |", "|---|---|---|---|"]
        for m in FAILURE_MODES:
            lines.append(f"| {m} | {modes[m]} | {100 * modes[m] / total:.0f}% | "
                         f"{100 * PAPER_FAILURE_RATIO[m] / 10:.0f}% |")  # fmt: skip
    extra = {"failure_modes_ours": modes,
             "failure_mode_rules": "see bidex_affordance/evaluation.py module docstring"}
    return _write_table(args, got, "table3", rows, lines, extra)


def _write_table(args: argparse.Namespace, got: Collected, name: str, rows: list,
                 lines: list[str], extra: dict | None = None) -> int:  # fmt: skip
    if getattr(args, "no_run", False) and any("--no-run" in v for v in got.skipped.values()):
        # a partial tabulation must not replace a complete table: print it, write nothing
        print("\n".join(lines))
        print(f"{name}: records are missing (see the notes above); {got.results / name}.json "
              "and .md are left as they were: run without --no-run to fill them")
        return 0
    payload = {"candidates_per_object": args.candidates, "quick": bool(args.quick),
               "rows": rows, "skipped": got.skipped, **(extra or {})}  # fmt: skip
    write_result(got.results / f"{name}.json", payload, got.checkpoints, got.data_manifest)
    md = [f"`{command_line()}`", ""] + lines
    if got.skipped:
        md += ["", "Not run: " + "; ".join(f"{k} ({v})" for k, v in got.skipped.items())]
    (got.results / f"{name}.md").write_text("\n".join(md) + "\n")
    print("\n".join(lines))
    return 0


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate k / n."""
    if n == 0:
        return (0.0, 1.0)
    p, d = k / n, 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def _pooled(records: list[dict], method: str, steps: int, objects: set[str]) -> dict | None:
    rows = [r for r in records if r["method"] == method and r["steps"] == steps
            and r["object"] in objects]  # fmt: skip
    if not rows:
        return None
    k, n = sum(r["n_success"] for r in rows), sum(r["n"] for r in rows)
    lo, hi = wilson_interval(k, n)
    cpu = sum(r["cpu_s"] for r in rows)
    return {"method": method, "steps": steps, "n_objects": len(rows), "n_success": k, "n": n,
            "rate": round(k / n, 4), "ci95": [round(lo, 4), round(hi, 4)],
            "valid_per_cpu_s": round(k / cpu, 5) if cpu else None,
            "by_object": {r["object"]: r["n_success"] for r in rows}}  # fmt: skip


def _ratio_interval(a: dict, b: dict, key: str, draws: int = 4000, seed: int = 0
                    ) -> list[float] | None:  # fmt: skip
    """95 % bootstrap interval (objects resampled with replacement) of a's pooled ``key``
    (rate or valid grasps per CPU-second) over b's, on the objects both ran."""
    import numpy as np

    common = sorted(set(a["by_object"]) & set(b["by_object"]))
    if not common:
        return None
    rng = np.random.default_rng(seed)
    pick = rng.integers(len(common), size=(draws, len(common)))
    num_a = np.array([a["by_object"][o] for o in common], float)
    num_b = np.array([b["by_object"][o] for o in common], float)
    if key == "rate":  # equal candidates per object: the ratio of the summed successes
        den_a = den_b = np.ones(len(common))
    else:
        den_a = np.array([a["cpu_by_object"][o] for o in common])
        den_b = np.array([b["cpu_by_object"][o] for o in common])
    ra = num_a[pick].sum(1) / den_a[pick].sum(1)
    rb = num_b[pick].sum(1) / den_b[pick].sum(1)
    ratio = np.where(rb > 0, ra / np.maximum(rb, 1e-12), np.inf)
    # no interpolation: a draw in which b validated nothing is an infinite ratio
    lo, hi = (float(v) for v in np.percentile(ratio, [2.5, 97.5], method="nearest"))
    return [round(lo, 3) if math.isfinite(lo) else None,
            round(hi, 3) if math.isfinite(hi) else None]


TARGET_METHODS = ("bimangrasp", "ours", "ours-ray", "oracle", "oracle-ray")


def cmd_targets(args: argparse.Namespace) -> int:
    """The affordance start's claims (paper Table I and Fig. 3), each with its interval and
    whether it holds, from the stored records (runs nothing)."""
    methods = _methods(args, TARGET_METHODS)
    budgets = {m: _budgets(args, m in BASELINES) for m in methods}
    args.no_run = True
    got = collect(args, methods, budgets)
    records = got.records
    groups = {"unseen": {r["object"] for r in records if r["split"] == "unseen"},
              "novel": {r["object"] for r in records if r["split"] == "novel"}}
    cells: dict[str, dict] = {}
    for g, objs in groups.items():
        for m in methods:
            for steps in budgets[m]:
                c = _pooled(records, m, steps, objs)
                if c:
                    c["split"] = g
                    c["cpu_by_object"] = {r["object"]: r["cpu_s"] for r in records
                                          if r["method"] == m and r["steps"] == steps
                                          and r["object"] in objs}  # fmt: skip
                    cells[f"{m}@{steps}/{g}"] = c

    def cell(key: str) -> dict | None:
        return cells.get(key)

    claims = []

    def ratio_claim(name: str, a: str, b: str, key: str, at_least: float) -> None:
        ca, cb = cell(a), cell(b)
        if not (ca and cb):
            claims.append({"claim": name, "holds": None, "why": f"no records for {a} or {b}"})
            return
        # both on the objects both ran (the oracle has no labels for some)
        common = sorted(set(ca["by_object"]) & set(cb["by_object"]))
        den = "cpu_by_object" if key == "cpu" else None
        va, vb = (sum(c["by_object"][o] for o in common)
                  / (sum(c[den][o] for o in common) if den else 1) for c in (ca, cb))
        ratio = va / vb if vb else float("inf")
        claims.append({"claim": name, "a": a, "b": b, "objects": len(common),
                       "value": round(ratio, 3), "ci95": _ratio_interval(ca, cb, key),
                       "target": at_least, "holds": bool(ratio >= at_least)})  # fmt: skip

    def rate_claim(name: str, a: str, op: str, level: float) -> None:
        ca = cell(a)
        if not ca:
            claims.append({"claim": name, "holds": None, "why": f"no records for {a}"})
            return
        holds = ca["rate"] >= level if op == ">=" else ca["rate"] > level
        claims.append({"claim": name, "a": a, "value": ca["rate"], "ci95": ca["ci95"],
                       "target": f"{op} {level}", "holds": bool(holds)})  # fmt: skip

    ratio_claim("ours@1K >= bimangrasp@10K (unseen)", "ours@1000/unseen",
                "bimangrasp@10000/unseen", "rate", 1.0)
    ratio_claim("ours@1K >= 2.5x bimangrasp@1K (unseen)", "ours@1000/unseen",
                "bimangrasp@1000/unseen", "rate", 2.5)
    rate_claim("ours@100 >= 10 % (unseen)", "ours@100/unseen", ">=", 0.10)
    rate_claim("ours@10 > 0 (unseen)", "ours@10/unseen", ">", 0.0)
    ratio_claim("oracle@1K >= ours@1K (unseen, objects with labels)", "oracle@1000/unseen",
                "ours@1000/unseen", "rate", 1.0)
    ratio_claim("validated grasps per CPU-second: ours@1K >= 5x bimangrasp@10K (unseen)",
                "ours@1000/unseen", "bimangrasp@10000/unseen", "cpu", 5.0)
    ratio_claim("grasp-ready start vs the paper's ray start, ours@1K (unseen)",
                "ours@1000/unseen", "ours-ray@1000/unseen", "rate", 1.0)
    ratio_claim("grasp-ready start vs the ray start, oracle@1K (unseen)",
                "oracle@1000/unseen", "oracle-ray@1000/unseen", "rate", 1.0)
    nov, uns = cell("ours@1000/novel"), cell("ours@1000/unseen")
    if nov and uns:
        gap = uns["rate"] - nov["rate"]
        # normal approximation of the difference of two independent proportions
        se = math.sqrt(uns["rate"] * (1 - uns["rate"]) / uns["n"]
                       + nov["rate"] * (1 - nov["rate"]) / nov["n"])  # fmt: skip
        claims.append({"claim": "novel within 5 points of unseen (ours@1K)",
                       "value": round(gap, 4), "unseen": uns["rate"], "novel": nov["rate"],
                       "ci95": [round(gap - 1.96 * se, 4), round(gap + 1.96 * se, 4)],
                       "target": "<= 0.05", "holds": bool(gap <= 0.05)})  # fmt: skip
    lines = ["| claim | value | 95 % interval | target | holds |", "|---|---|---|---|---|"]
    for c in claims:
        ci = c.get("ci95")
        ci_s = "-".join("inf" if v is None else f"{v:.3g}" for v in ci) if ci else "—"
        value = c.get("value", "—")
        held = {True: "yes", False: "no", None: "not measured"}[c["holds"]]
        lines.append(f"| {c['claim']} | {value} | {ci_s} | {c.get('target', '—')} | {held} |")
    lines += ["", "| method | steps | split | valid | rate | 95 % interval | valid per CPU-s |",
              "|---|---|---|---|---|---|---|"]
    for key, c in cells.items():
        split = key.split("/")[1]
        lines.append(f"| {c['method']} | {c['steps']} | {split} | {c['n_success']}/{c['n']} | "
                     f"{100 * c['rate']:.1f}% | {100 * c['ci95'][0]:.1f}-"
                     f"{100 * c['ci95'][1]:.1f}% | {c['valid_per_cpu_s']} |")  # fmt: skip
    for c in cells.values():
        c.pop("cpu_by_object", None)
    return _write_table(args, got, "targets", claims, lines, {"cells": cells})


COMMANDS = {"table1": cmd_table1, "steps": cmd_steps, "table3": cmd_table3,
            "targets": cmd_targets}
