"""Commands of this module are added to the shared app on import (filled in by its issue)."""

from __future__ import annotations

from sgpr_logs.cli.app import app  # noqa: F401
