"""bidex_affordance."""
