"""bidex."""
