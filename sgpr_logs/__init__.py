"""sgpr-logs: loop-closure detection in recorded LiDAR drives with SG-PR semantic graphs."""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

__all__ = ["__version__", "detect"]


def detect(path: Any, **options: Any) -> Any:
    """Run loop-closure detection on a log; returns the candidates as a pandas DataFrame.

    Imported lazily so that `import sgpr_logs` stays cheap (no torch, no readers).
    """
    from sgpr_logs.pipeline import detect as _detect

    return _detect(path, **options)
