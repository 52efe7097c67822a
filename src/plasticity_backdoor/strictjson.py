"""JSON as strict parsers read it (``jq``, JavaScript, ``json.loads(..., parse_constant=...)``): a
NaN or an infinity is written as null, never as the bare ``NaN`` / ``Infinity`` Python's json
module writes by default. Every JSON the tool prints or saves goes through ``dumps``."""

from __future__ import annotations

import json
import math
from typing import Any


def finite(x: Any) -> Any:
    """``x`` with every non-finite float (NaN, +-inf; NumPy's float64 is one) replaced by None, recursively
    through dicts, lists and tuples (tuples become lists, as JSON has them)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite(v) for v in x]
    return x


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of ``finite(obj)``; ``allow_nan=False`` makes any value that slipped through
    an error here rather than a file a strict parser refuses."""
    return json.dumps(finite(obj), allow_nan=False, **kwargs)


def strict_loads(text: str) -> Any:
    """Parse as a strict parser does: the NaN / Infinity tokens are refused (``ValueError``)."""

    def refuse(token: str) -> Any:
        raise ValueError(f"{token} is not JSON (a strict parser refuses it)")

    return json.loads(text, parse_constant=refuse)
