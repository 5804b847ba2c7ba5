"""Load and save weights: the authors' released state dict and our own checkpoints.

Our checkpoint is a plain dict (tensors, numbers, strings) so `torch.load(weights_only=True)`
reads it without unpickling code:

    {"format": "sgpr-logs-model", "format_version": 1,
     "network": NetworkConfig fields, "coordinates": "raw" | "gravity",
     "state_dict": {...}, "training": {...} (optional: config, epoch, metrics),
     "optimizer": {...} (optional, resumable checkpoints only)}

The authors' file is a bare state dict saved from `DataParallel` (keys prefixed `module.`); their
network takes raw sensor-frame centroids, so it loads with coordinates "raw".
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from sgpr_logs.errors import ModelError
from sgpr_logs.model.features import COORDINATE_MODES
from sgpr_logs.model.network import NetworkConfig, SGPRNet

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "sgpr-logs-model"
CHECKPOINT_VERSION = 1
DEFAULT_WEIGHTS_NAME = "sgpr_default.pt"


@dataclass
class LoadedWeights:
    """A network with its weights, the coordinate mode it expects and where it came from."""

    net: SGPRNet
    coordinates: str
    source: str
    kind: str  # "authors" or "checkpoint"
    training: dict[str, Any] = field(default_factory=dict)
    optimizer: dict[str, Any] | None = None


def default_weights_path() -> Path:
    """The model shipped in the package."""
    return Path(str(resources.files("sgpr_logs") / "data" / DEFAULT_WEIGHTS_NAME))


def _strip_prefix(state: dict[str, Any]) -> dict[str, Any]:
    return {k.removeprefix("module."): v for k, v in state.items()}


def _load_state(net: SGPRNet, state: dict[str, Any], path: Path) -> None:
    try:
        net.load_state_dict(_strip_prefix(state), strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "state dict does not match"
        message = f"weights do not fit the SG-PR network: {first}"
        raise ModelError(message, path=path, option="--weights") from exc


def load_weights(path: str | Path | None = None) -> LoadedWeights:
    """Weights from `path` (ours or the authors' .pth), or the shipped default when None."""
    path = default_weights_path() if path is None else Path(path)
    if not path.is_file():
        raise ModelError("weights file not found", path=path, option="--weights")
    try:
        # torch warns before some refusals (a foreign pickle's protocol): the one-line error below
        # says what matters, so its warnings are logged only when the file does load.
        with warnings.catch_warnings(record=True) as said:
            warnings.simplefilter("always")
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged or foreign file
        message = f"not a loadable weights file ({type(exc).__name__})"
        raise ModelError(message, path=path, option="--weights") from exc
    for w in said:
        log.warning("%s: %s", path, w.message)
    if not isinstance(obj, dict):
        raise ModelError("weights file holds no state dict", path=path, option="--weights")
    if obj.get("format") == CHECKPOINT_FORMAT:
        version = int(obj.get("format_version", 0))
        if version > CHECKPOINT_VERSION:
            raise ModelError(f"checkpoint format version {version} is newer than this sgpr-logs", path=path)
        names = {f.name for f in fields(NetworkConfig)}
        config = NetworkConfig(**{k: int(v) for k, v in dict(obj.get("network", {})).items() if k in names})
        coordinates = str(obj.get("coordinates", "gravity"))
        if coordinates not in COORDINATE_MODES:
            raise ModelError(f"checkpoint names unknown coordinate mode {coordinates!r}", path=path)
        net = SGPRNet(config)
        _load_state(net, obj["state_dict"], path)
        return LoadedWeights(
            net, coordinates, str(path), "checkpoint", dict(obj.get("training", {})), obj.get("optimizer")
        )
    if all(isinstance(v, torch.Tensor) for v in obj.values()):
        net = SGPRNet(NetworkConfig())
        _load_state(net, obj, path)
        return LoadedWeights(net, "raw", str(path), "authors")
    raise ModelError(
        "unrecognised weights file (neither an sgpr-logs checkpoint nor a state dict)",
        path=path,
    )


def checkpoint_dict(
    net: SGPRNet,
    coordinates: str,
    training: dict[str, Any] | None = None,
    optimizer: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The checkpoint as a plain dict (what `save_checkpoint` writes)."""
    out: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "network": net.config.to_dict(),
        "coordinates": coordinates,
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "training": training or {},
    }
    if optimizer is not None:
        out["optimizer"] = optimizer
    return out


def save_checkpoint(path: str | Path, checkpoint: dict[str, Any]) -> None:
    """Write atomically: a crash never leaves a half-written checkpoint under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(checkpoint, tmp)
    tmp.replace(path)
