"""Robot models (Pinocchio), demonstrations and the simulated robot process."""
