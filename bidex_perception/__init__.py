"""bidex_perception."""
