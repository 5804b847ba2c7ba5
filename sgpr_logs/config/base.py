"""The one validation style of every configuration: frozen, strict pydantic models (`Section`), and
the one converter of a pydantic `ValidationError` into the project's one-line `ConfigError`.

Strict means a value has the type of its field: no "1" for 1, no true for an integer and no 1 for
a boolean; integers are fine for floats, and lists (what YAML and JSON give) for tuple fields.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path, PurePath
from typing import Annotated, Any, ClassVar

from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError
from pydantic.fields import FieldInfo
from typing_extensions import Self

from sgpr_logs.errors import ConfigError


def _path_to_str(value: Any) -> Any:
    return str(value) if isinstance(value, PurePath) else value


def _list_to_tuple(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


# A file name: a string in the tree (and in config.yaml); a Path is taken as its string.
PathStr = Annotated[str, BeforeValidator(_path_to_str)]
# A tuple field that YAML, TOML and JSON can give as a list.
FloatTuple = Annotated[tuple[float, ...], BeforeValidator(_list_to_tuple)]
IntTuple = Annotated[tuple[int, ...], BeforeValidator(_list_to_tuple)]


class Section(BaseModel):
    """A node of a configuration tree. Constructing one with a bad value raises ConfigError naming
    the dotted key (`section` is this class's place in its tree, "" for a root)."""

    model_config = ConfigDict(strict=True, frozen=True, extra="forbid")
    section: ClassVar[str] = ""
    # Whether a field without a flag is set in a --config file (False: the train command's options).
    in_config_file: ClassVar[bool] = True
    # Old flat keys whose leaf name changed: old name -> dotted path (a root only, see `old_keys`).
    renamed: ClassVar[dict[str, str]] = {}

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise config_error(exc, type(self)) from None

    @classmethod
    def build(cls, data: Any, path: str | Path | None = None) -> Self:
        """Validate plain data (a file's mapping), naming `path` in the error."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise config_error(exc, cls, path) from None

    def replace(self, **changes: Any) -> Self:
        """A copy with some fields changed (validated; nested sections may be given as mappings)."""
        return type(self)(**{**dict(self), **changes})

    def to_dict(self) -> dict[str, Any]:
        """Plain data for YAML / JSON, in the tree's order."""
        return self.model_dump(mode="json")


# Pydantic calls a model's own __init__ also for the sections nested in a mapping it validates;
# marked as a base __init__ it is called only when a section is constructed directly, so that a
# nested error reaches the root's converter whole (its full dotted key, and the file's name).
setattr(Section.__init__, "__pydantic_base_init__", True)  # noqa: B010


def section_type(info: FieldInfo) -> type[Section] | None:
    """The Section class of a field that holds a section, else None."""
    ann = info.annotation
    return ann if isinstance(ann, type) and issubclass(ann, Section) else None


def leaves(cls: type[Section], prefix: str = "") -> Iterator[tuple[str, FieldInfo]]:
    """(dotted path, field) of every leaf of the tree under `cls`, in declaration order."""
    for name, info in cls.model_fields.items():
        sub = section_type(info)
        dotted = f"{prefix}{name}"
        if sub is None:
            yield dotted, info
        else:
            yield from leaves(sub, f"{dotted}.")


def field_at(cls: type[Section], dotted: str) -> FieldInfo | None:
    """The field at a dotted path under `cls` (a section or a leaf), None when there is none."""
    node: type[Section] | None = cls
    info: FieldInfo | None = None
    for part in dotted.split("."):
        if node is None or part not in node.model_fields:
            return None
        info = node.model_fields[part]
        node = section_type(info)
    return info


def flag_of(info: FieldInfo | None) -> str | None:
    extra = info.json_schema_extra if info is not None else None
    flag = extra.get("flag") if isinstance(extra, dict) else None
    return flag if isinstance(flag, str) else None


def option_hint(cls: type[Section], dotted: str, path: str | Path | None = None) -> str | None:
    """What sets the key at `dotted` under `cls`: its flag, or its key in a config file (the file
    named when the value came from one)."""
    flag = flag_of(field_at(cls, dotted))
    key = f"{cls.section}.{dotted}" if cls.section else dotted
    if path is not None:
        return f"{key} in the config file" + (f" or {flag}" if flag else "")
    if flag or not cls.in_config_file:
        return flag
    return f"{key} in a --config file"


def old_keys(cls: type[Section]) -> dict[str, str]:
    """Old flat key -> dotted path: every leaf whose name is unique in the tree under its own name,
    plus the root's explicit `renamed` map (leaves whose name changed)."""
    by_leaf: dict[str, list[str]] = {}
    for dotted, _ in leaves(cls):
        by_leaf.setdefault(dotted.rsplit(".", 1)[-1], []).append(dotted)
    table = {leaf: paths[0] for leaf, paths in by_leaf.items() if len(paths) == 1 and "." in paths[0]}
    return {**table, **cls.renamed}


def _dotted(cls: type[Section], loc: tuple[int | str, ...]) -> tuple[str, type[Section]]:
    """The dotted key of an error location (union tags dropped) and the section holding it."""
    key, holder = "", cls
    node: type[Section] | None = cls
    for part in loc:
        if isinstance(part, int):
            key += f"[{part}]"
        elif node is not None and part in node.model_fields:
            key = f"{key}.{part}" if key else part
            holder = node
            node = section_type(node.model_fields[part])
        elif node is not None and not key.endswith("]"):  # an unknown key: name it
            key = f"{key}.{part}" if key else part
            holder = node
            node = None
    return key, holder


_MESSAGES = {
    "greater_than_equal": "must be at least {ge}",
    "greater_than": "must be greater than {gt}",
    "less_than_equal": "must be at most {le}",
    "less_than": "must be less than {lt}",
    "int_type": "expected an integer",
    "float_type": "expected a number",
    "bool_type": "expected true or false",
    "string_type": "expected a string",
    "tuple_type": "expected a list",
    "finite_number": "must be a finite number",
    "literal_error": "must be one of {expected}",
    "model_type": "expected a mapping of keys to values",
    "dict_type": "expected a mapping of keys to values",
}


def config_error(exc: ValidationError, cls: type[Section], path: str | Path | None = None) -> ConfigError:
    """The first error of `exc` as a one-line ConfigError: dotted key, what is wrong, the value,
    the file (when it came from one) and the option that fixes it."""
    err = exc.errors(include_url=False)[0]
    key, holder = _dotted(cls, tuple(err["loc"]))
    full = f"{cls.section}.{key}" if cls.section and key else key or cls.section
    kind, ctx = err["type"], err.get("ctx", {})
    if kind == "extra_forbidden":
        now = old_keys(cls).get(key) if holder is cls and "." not in key else None
        if now is not None:
            return ConfigError(
                f"unknown key {key!r}: it is now {now!r}", path=path, option=option_hint(cls, now)
            )
        names = ", ".join(holder.model_fields)
        return ConfigError(f"unknown key {full!r}", path=path, option=f"one of: {names}")
    if kind == "greater_than" and ctx.get("gt") == 0:
        text = "must be positive"
    elif kind == "value_error":
        text = str(ctx.get("error", err["msg"]))
    elif kind in _MESSAGES:
        text = _MESSAGES[kind].format(**{k: f"{v:g}" if isinstance(v, float) else v for k, v in ctx.items()})
    else:
        text = err["msg"][:1].lower() + err["msg"][1:]
    value = err.get("input")
    if not isinstance(value, (dict, list, tuple)) and kind not in ("missing", "value_error"):
        text += f", got {value!r}"
    message = f"{full}: {text}" if full else text
    hint = option_hint(cls, key, path) if key and field_at(cls, key.split("[")[0]) is not None else "--config"
    return ConfigError(message, path=path, option=hint)
