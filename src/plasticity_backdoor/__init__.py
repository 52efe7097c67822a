"""plasticity-backdoor: plasticity interventions vs backdoor attacks in deep RL, in JAX.

The Python API (``api.py``), loaded on first use so that ``import plasticity_backdoor`` stays light:

- ``run(env=..., task=..., attack=..., ...)``: build and run one case over its seeds;
- ``run_grid(grid, db, ...)``: run a grid into a resumable store;
- ``runs(path, ...)``: stores and exports as one pandas DataFrame;
- ``CaseRequest``: a case by name, for ``run``.
"""

__version__ = "0.1.0"

__all__ = ["CaseRequest", "run", "run_grid", "runs"]


def __getattr__(name: str):
    if name in ("run", "run_grid", "runs"):
        from importlib import import_module

        return getattr(import_module("plasticity_backdoor.api"), name)
    if name == "CaseRequest":
        from importlib import import_module

        return import_module("plasticity_backdoor.study.cases").CaseRequest
    raise AttributeError(f"module 'plasticity_backdoor' has no attribute {name!r}")
