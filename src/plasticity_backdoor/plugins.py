"""Users' own attacks and interventions, from outside the package: ``PBD_PLUGINS`` names Python
modules or ``.py`` files (separated by ``,``), each of which registers its plug-ins when imported
(``interventions.register(...)``, ``attacks.register(...)``: the one registry line of its file).

They are imported the first time a name is not found (an intervention, a hyperparameter, an
attack), so ``pbd run``, ``pbd study``, the Python API and a study's worker processes all see them
without a flag of their own."""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from pathlib import Path

ENV = "PBD_PLUGINS"
_loaded: set[str] = set()


def load() -> list[str]:
    """Import every plug-in ``PBD_PLUGINS`` names that is not imported yet; returns them. A name that
    cannot be imported is one line (``ConfigError``) saying which and why."""
    from plasticity_backdoor.config import ConfigError

    done = []
    for item in (x.strip() for x in os.environ.get(ENV, "").split(",")):
        if not item or item in _loaded:
            continue
        _loaded.add(item)  # before importing: a plug-in that imports the registry does not load itself again
        try:
            if item.endswith(".py"):
                path = Path(item).expanduser().resolve()
                name = f"pbd_plugin_{path.stem}"
                spec = importlib.util.spec_from_file_location(name, path)
                if spec is None or spec.loader is None or not path.is_file():
                    raise FileNotFoundError(f"no such file {path}")
                module = importlib.util.module_from_spec(spec)
                sys.modules[name] = module
                spec.loader.exec_module(module)
            else:
                importlib.import_module(item)
        except ConfigError:
            raise
        except Exception as e:  # noqa: BLE001 - any failure of a user's module is one line
            _loaded.discard(item)
            raise ConfigError(f"{ENV}: cannot import plug-in {item!r} ({type(e).__name__}: {e}); "
                              f"{ENV} takes module names or .py files, separated by ','") from None
        done.append(item)
    return done
