"""bidex_affordance."""

#: second-hand target definitions (bidex_affordance.labels.second_hand_targets); here, not
#: in labels.py, so that the command line can offer them without importing torch
SECOND_TARGETS = ("pair", "compatible")
