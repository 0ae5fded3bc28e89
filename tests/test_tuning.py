"""Variant specs of the settings-choosing scripts (bidex/tuning.py)."""

from bidex.tuning import parse_variant


def test_a_variant_spec_names_its_overrides():
    assert parse_variant("default") == ("default", {})
    assert parse_variant("w2:weight=2, margin=3") == ("w2", {"weight": 2.0, "margin": 3.0})
    assert parse_variant("rerank:init.prior_rerank=1") == ("rerank", {"init.prior_rerank": 1.0})
