"""The SG-PR network (the authors' exact layers and weights), features, all-pairs scoring, training."""

from __future__ import annotations

from sgpr_logs.model.sgpr_model import SGPRModel

__all__ = ["SGPRModel"]
