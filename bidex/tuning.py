"""Shared pieces of the settings-choosing scripts (``scripts/tune_*.py``)."""

from __future__ import annotations


def parse_variant(text: str) -> tuple[str, dict[str, float]]:
    """A variant spec, ``name`` or ``name:field=value,field=value`` -> (name, {field: value});
    which fields are meant (an AnnealingConfig's, a ReachConfig's) is the script's."""
    name, _, spec = text.partition(":")
    overrides = {}
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        overrides[key.strip()] = float(value)
    return name, overrides


def seen_trial_objects(objects: list[str] | None) -> list[str]:
    """``objects`` (default: the trial protocol's seen objects), all of them seen instances:
    settings are chosen on seen objects only (SystemExit naming any other)."""
    from bidex.trials import TRIAL_OBJECTS
    from bidex_common.objects import list_objects

    split_of = {i.id: i.split for i in list_objects(None)}
    chosen = objects or [o for o in TRIAL_OBJECTS if split_of.get(o) == "seen"]
    bad = [o for o in chosen if split_of.get(o) != "seen"]
    if bad:
        raise SystemExit(f"error: settings are chosen on seen objects only; not seen: {bad}")
    return chosen


def trial_variant_row(name: str, records: list[dict]) -> dict:
    """One variant's trials: lifted with a 95 % interval, arm failures, failures by stage
    (printed as a line too)."""
    from collections import Counter

    from bidex.eval_cmds import wilson_interval
    from bidex.trials import ARM_STAGES

    ok = sum(r["success"] for r in records)
    stages = Counter(r["stage"] for r in records if not r["success"])
    arm = sum(stages[s] for s in ARM_STAGES)
    lo, hi = wilson_interval(ok, len(records))
    print(f"{name:28s} {ok:3d}/{len(records)} lifted [{lo:.0%}-{hi:.0%}], arm failures {arm}, "
          f"{dict(stages)}")  # fmt: skip
    return {"variant": name, "trials": len(records), "successes": ok, "interval95": [lo, hi],
            "arm_failures": arm, "failures_by_stage": dict(stages)}  # fmt: skip
