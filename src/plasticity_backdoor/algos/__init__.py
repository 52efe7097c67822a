"""Learning algorithms as pure init / rollout / update functions."""
