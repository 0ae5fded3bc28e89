"""The grasp graph's refinement defaults, import-light (no torch): the refine node's
parameters and ``bidex trials`` read them here."""

#: optimiser steps when a request gives none
GRAPH_STEPS = 600
#: hand pairs optimised when a request gives none. 32, not 16: on the seen trial objects 41 of
#: 50 lifted against 38 (results/tune_candidates.json), and a step of 32 costs little more
#: than one of 16 (median refine 13.6 s against 11.7 s in those trials)
GRAPH_CANDIDATES = 32
