"""Baselines of the paper's tables that are machinery of their own: DDPM+Opt's grasp
diffusion prior (:mod:`bidex_baselines.ddpm`). The random-start baselines (``bimangrasp``,
``uni2bim``) are configurations of the one optimiser (:mod:`bidex_refine.methods`)."""
