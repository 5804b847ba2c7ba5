"""The tree's command-line face: which `detect` flag sets which key, and the help text of each,
both read from the fields (sgpr_logs/cli/ declares the options; tests/test_cli_words.py checks
that the two agree both ways)."""

from __future__ import annotations

from sgpr_logs.config.base import field_at, flag_of, leaves
from sgpr_logs.config.sections import DetectConfig


def flag_table() -> dict[str, str]:
    """Dotted path -> `detect` flag, for every field that has one (tree order)."""
    return {dotted: flag for dotted, info in leaves(DetectConfig) if (flag := flag_of(info)) is not None}


def _field(dotted: str):
    info = field_at(DetectConfig, dotted)
    if info is None:
        raise KeyError(dotted)
    return info


def help_default(dotted: str) -> str:
    """A field's default as the help shows it ("0.5", "off")."""
    value = _field(dotted).default
    if value is None:
        return "off"
    return f"{value:g}" if isinstance(value, float) else str(value)


def help_text(dotted: str) -> str:
    """The help of the field at `dotted`: its description, with its default unless the
    description names one itself, there is none (null) or the field is an on/off switch."""
    info = _field(dotted)
    text = info.description or ""
    if "default" in text or info.default is None or isinstance(info.default, bool):
        return text
    return f"{text.rstrip('.')} (default {help_default(dotted)})."


def absolute_path(dotted: str) -> bool:
    """Whether the CLI stores the field's path made absolute (weights: a run's config.yaml is
    used from other folders)."""
    extra = _field(dotted).json_schema_extra
    return isinstance(extra, dict) and bool(extra.get("absolute"))
