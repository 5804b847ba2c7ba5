"""Config files (nested YAML, TOML or JSON), the effective config.yaml, and overrides.

The override rule, one for the Python API (`resolve_config`, `run_detection(..., **overrides)`)
and the command line (`--set`, the flags): a key is
- a section name with a mapping, merged over that section (`verification={"seed": 1}`),
- a dotted path (`"graph.max_nodes"`), or a top-level field (`workers`),
- or a leaf name that is unique in the tree (`threshold`, `cloud_topic`); a leaf name that two
  sections share (`seed`) raises and asks for the section.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from sgpr_logs.config.base import leaves, old_keys
from sgpr_logs.config.sections import DetectConfig
from sgpr_logs.errors import ConfigError

SUFFIXES = (".yaml", ".yml", ".toml", ".json")


def _parse(path: Path) -> Any:
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read config file: {exc.strerror}", path=path, option="--config") from exc
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ConfigError("config file must end in .yaml, .yml, .toml or .json", path=path, option="--config")
    try:
        if suffix == ".toml":
            if sys.version_info >= (3, 11):
                import tomllib
            else:  # Python 3.10
                import tomli as tomllib
            return tomllib.loads(text.decode("utf-8"))
        import yaml  # YAML 1.2 reads JSON too

        return yaml.safe_load(text.decode("utf-8"))
    except Exception as exc:  # any parser error is the user's file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"cannot parse config file: {first}", path=path, option="--config") from exc


def load_config(path: str | Path, base: DetectConfig | None = None) -> DetectConfig:
    """A config file read over `base` (default: the defaults)."""
    path = Path(path)
    data = _parse(path)
    return config_from_mapping({} if data is None else data, base=base, path=path)


def load_run_config(path: str | Path) -> DetectConfig:
    """A results folder's own config.yaml, also one an older version wrote with flat keys
    (`threshold:` for `retrieval.threshold`): a file we wrote, so its old keys are moved to their
    place rather than refused (as a checkpoint's stored training config is read)."""
    path = Path(path)
    data = _parse(path)
    if isinstance(data, dict):
        table = old_keys(DetectConfig)
        flat = {k: data.pop(k) for k in list(data) if k in table and k not in DetectConfig.model_fields}
        data = _merge(data, nested({table[k]: v for k, v in flat.items()}))
    return config_from_mapping({} if data is None else data, path=path)


def config_from_mapping(
    data: Any, base: DetectConfig | None = None, path: str | Path | None = None
) -> DetectConfig:
    """A config from nested plain data over `base`, sections merged key by key."""
    if not isinstance(data, dict):
        raise ConfigError("config must be a mapping of section names to values", path=path, option="--config")
    merged = _merge((base or DetectConfig()).model_dump(), data)
    return DetectConfig.build(merged, path)


def _merge(base: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
    """`data` over `base`; a mapping over a section merges, anything else replaces."""
    out = dict(base)
    for key, value in data.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def dump_config(cfg: DetectConfig) -> str:
    """The effective configuration as YAML in the tree's order, loadable with `--config`."""
    import yaml

    return yaml.safe_dump(cfg.to_dict(), sort_keys=False, default_flow_style=False)


def leaf_paths() -> dict[str, list[str]]:
    """Leaf name -> the dotted paths that end in it."""
    out: dict[str, list[str]] = {}
    for dotted, _ in leaves(DetectConfig):
        out.setdefault(dotted.rsplit(".", 1)[-1], []).append(dotted)
    return out


def override_path(key: str) -> str:
    """The dotted path an override key names (see the module docstring), or ConfigError."""
    if "." in key or key in DetectConfig.model_fields:
        return key
    paths = leaf_paths().get(key, [])
    if len(paths) == 1:
        return paths[0]
    if paths:
        sections = " or ".join(f"{p.split('.')[0]}={{{key!r}: ...}}" for p in paths)
        raise ConfigError(f"ambiguous option {key!r}: {', '.join(paths)}", option=sections)
    now = old_keys(DetectConfig).get(key)
    if now is not None:
        raise ConfigError(f"unknown option {key!r}: it is now {now!r}", option=now.rsplit(".", 1)[-1])
    raise ConfigError(f"unknown option {key!r}", option="a section name, a dotted path or a leaf name")


def nested(overrides: dict[str, Any]) -> dict[str, Any]:
    """Overrides as a nested mapping (keys resolved by `override_path`)."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        *parents, leaf = override_path(key).split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{part!r} is a value, not a section", option=key)
        if isinstance(value, dict) and isinstance(node.get(leaf), dict):
            node[leaf] = _merge(node[leaf], value)
        else:
            node[leaf] = value
    return out


def apply_overrides(cfg: DetectConfig, overrides: dict[str, Any]) -> DetectConfig:
    """`cfg` with the overrides applied (validated)."""
    return config_from_mapping(nested(overrides), base=cfg) if overrides else cfg


def resolve_config(
    config: DetectConfig | str | Path | dict | None, overrides: dict[str, Any]
) -> DetectConfig:
    """A DetectConfig from a config object / file / nested mapping, plus overrides (module docstring)."""
    if config is None:
        cfg = DetectConfig()
    elif isinstance(config, DetectConfig):
        cfg = config
    elif isinstance(config, dict):
        cfg = config_from_mapping(config)
    else:
        cfg = load_config(config)
    return apply_overrides(cfg, overrides)
