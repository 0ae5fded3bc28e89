"""bidex_sim_bridge."""
