"""bidex_refine."""
