"""plasticity-backdoor: plasticity interventions vs backdoor attacks in deep RL, in JAX."""

__version__ = "0.1.0"

