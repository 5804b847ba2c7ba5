"""Where the commands write: data on stdout, everything for the person at the terminal on stderr."""

from __future__ import annotations

import json
import math
import sys
from typing import Any


def status_console():
    """The rich console for progress bars, summary tables and status lines (stderr)."""
    from rich.console import Console

    return Console(stderr=True)


def _plain(value: Any) -> Any:
    """numpy scalars and arrays, paths: as JSON has them."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "__fspath__"):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON data")


def _finite(value: Any) -> Any:
    """NaN and infinities are not JSON: null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def print_json(obj: dict[str, Any]) -> None:
    """One JSON object on one line of stdout (for `jq`, scripts and CI)."""
    text = json.dumps(_finite(json.loads(json.dumps(obj, default=_plain))), sort_keys=True, allow_nan=False)
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
