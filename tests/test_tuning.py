"""Variant specs and trial tables of the settings-choosing scripts (bidex/tuning.py)."""

import pytest

from bidex.tuning import parse_variant, seen_trial_objects, trial_variant_row


def test_a_variant_spec_names_its_overrides():
    assert parse_variant("default") == ("default", {})
    assert parse_variant("w2:weight=2, margin=3") == ("w2", {"weight": 2.0, "margin": 3.0})
    assert parse_variant("rerank:init.prior_rerank=1") == ("rerank", {"init.prior_rerank": 1.0})


def test_settings_are_chosen_on_seen_objects_only():
    default = seen_trial_objects(None)
    assert default and "box/000" in default and "kettle/010" not in default
    assert seen_trial_objects(["pot/001"]) == ["pot/001"]
    with pytest.raises(SystemExit, match=r"not seen: \['kettle/010'\]"):
        seen_trial_objects(["pot/001", "kettle/010"])


def test_a_variant_row_counts_lifts_and_arm_failures():
    recs = [{"success": True, "stage": ""}, {"success": False, "stage": "ik"},
            {"success": False, "stage": "execute:lift"}, {"success": True, "stage": ""}]
    row = trial_variant_row("v", recs)
    assert (row["trials"], row["successes"], row["arm_failures"]) == (4, 2, 1)
    assert row["failures_by_stage"] == {"ik": 1, "execute:lift": 1}
    lo, hi = row["interval95"]
    assert 0 < lo < 0.5 < hi < 1
