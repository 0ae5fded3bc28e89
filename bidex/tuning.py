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
