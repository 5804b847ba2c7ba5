"""The configuration tree of `detect` (sections.py), the training config (training.py), their
one validation style (base.py), config files and overrides (files.py), the command-line flags
(flags.py) and the shared lists of choices (constants.py).

This package imports neither the reader, the model nor typer: they import it.
"""

from sgpr_logs.config.base import Section, option_hint
from sgpr_logs.config.files import (
    apply_overrides,
    config_from_mapping,
    dump_config,
    load_config,
    load_run_config,
    override_path,
    resolve_config,
)
from sgpr_logs.config.flags import flag_table, help_default, help_text
from sgpr_logs.config.sections import (
    DetectConfig,
    EvaluationConfig,
    GraphConfig,
    KeyframeConfig,
    ModelConfig,
    OutputsConfig,
    ReadOptions,
    RetrievalConfig,
    VerificationConfig,
)

__all__ = [
    "DetectConfig",
    "EvaluationConfig",
    "GraphConfig",
    "KeyframeConfig",
    "ModelConfig",
    "OutputsConfig",
    "ReadOptions",
    "RetrievalConfig",
    "Section",
    "VerificationConfig",
    "apply_overrides",
    "config_from_mapping",
    "dump_config",
    "flag_table",
    "help_default",
    "help_text",
    "load_config",
    "load_run_config",
    "option_hint",
    "override_path",
    "resolve_config",
]
