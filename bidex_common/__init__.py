"""bidex_common."""
