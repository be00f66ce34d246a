"""Action-conditioned tactile video prediction (the paper's deep predictive model)."""
