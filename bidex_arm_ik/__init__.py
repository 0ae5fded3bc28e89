"""bidex_arm_ik."""
