"""Pose-driven keyframe selection: a new keyframe once the sensor has moved far enough.

A scan becomes a keyframe when, relative to the last keyframe, the sensor has moved at least
`distance_m`, or turned at least `angle_deg`, or `time_s` has passed; the first scan is always a
keyframe. Distance is the straight-line displacement from the last keyframe, not the summed path,
so pose jitter of a vehicle standing still does not add up to new keyframes. The angle is that of
the relative rotation (any axis), so it needs no assumption about how the sensor is mounted.
Criteria set to None are off; with all off every scan is a keyframe.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from sgpr_logs.config import KeyframeConfig
from sgpr_logs.records import PosedScan
from sgpr_logs.transforms import cos_angle_between

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Keyframe:
    """A selected scan: its keyframe index, the index of the source scan, its stamp and pose."""

    index: int
    scan_index: int
    stamp_ns: int
    pose: np.ndarray  # (4, 4) float64, fixed <- sensor


class Keyframer:
    """Streaming selector: feed poses in time order, get a `Keyframe` back for each one kept."""

    def __init__(self, config: KeyframeConfig | None = None) -> None:
        self.config = KeyframeConfig() if config is None else config
        self._last: Keyframe | None = None
        self._before: Keyframe | None = None  # the keyframe before the last, for `retract`
        self._count = 0
        self._seen = 0
        self._cos_limit = (
            None
            if self.config.angle_deg is None
            else math.cos(math.radians(min(self.config.angle_deg, 180.0)))
        )

    @property
    def count(self) -> int:
        """Keyframes selected so far."""
        return self._count

    def accept(self, stamp_ns: int, pose: np.ndarray, scan_index: int | None = None) -> Keyframe | None:
        """The keyframe this scan becomes, or None when it is too close to the last keyframe.

        `scan_index` defaults to the number of poses fed so far. A stamp earlier than the last
        keyframe's is skipped with a warning (damaged or unsorted logs).
        """
        scan_index = self._seen if scan_index is None else int(scan_index)
        self._seen += 1
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            log.warning("scan %d at %d ns has no valid pose; skipped for keyframing", scan_index, stamp_ns)
            return None
        last = self._last
        if last is not None:
            if stamp_ns < last.stamp_ns:
                log.warning(
                    "scan %d stamp %d ns is earlier than the last keyframe's (%d ns); skipped",
                    scan_index,
                    stamp_ns,
                    last.stamp_ns,
                )
                return None
            if not self._far_enough(last, stamp_ns, pose):
                return None
        kf = Keyframe(self._count, scan_index, int(stamp_ns), pose.copy())
        self._before = self._last
        self._last = kf
        self._count += 1
        return kf

    def retract(self) -> None:
        """Take back the keyframe just accepted (its cloud turned out empty or undecodable), so
        spacing goes on from the one before, as if that scan had never been offered."""
        if self._last is not None and self._count > 0:
            self._last, self._count = getattr(self, "_before", None), self._count - 1
            self._before = None

    def _far_enough(self, last: Keyframe, stamp_ns: int, pose: np.ndarray) -> bool:
        cfg = self.config
        if cfg.distance_m is None and cfg.angle_deg is None and cfg.time_s is None:
            return True
        if cfg.distance_m is not None:
            step = pose[:3, 3] - last.pose[:3, 3]
            if float(step @ step) >= cfg.distance_m**2:
                return True
        if self._cos_limit is not None:
            cos_angle = cos_angle_between(last.pose[:3, :3], pose[:3, :3])
            if cos_angle <= self._cos_limit + 1e-12:
                return True
        return cfg.time_s is not None and (stamp_ns - last.stamp_ns) >= cfg.time_s * 1e9

    def select(self, scans: Iterable[PosedScan]) -> Iterator[tuple[Keyframe, PosedScan]]:
        """The keyframes of a stream of posed scans (the scan's own index is the source index)."""
        for ps in scans:
            kf = self.accept(ps.scan.stamp_ns, ps.pose, ps.scan.index)
            if kf is not None:
                yield kf, ps


def select_keyframes(
    stamps_ns: Iterable[int], poses: Iterable[np.ndarray], config: KeyframeConfig | None = None
) -> list[Keyframe]:
    """Keyframes of a whole pose sequence (scan index = position in the sequence)."""
    keyframer = Keyframer(config)
    out = []
    for i, (stamp, pose) in enumerate(zip(stamps_ns, poses, strict=True)):
        kf = keyframer.accept(int(stamp), pose, i)
        if kf is not None:
            out.append(kf)
    return out


@runtime_checkable
class ScanFilter(Protocol):
    """`keep(stamp_ns, pose, index)` for `sync.posed_scans`: True for the scans that become
    keyframes, asked before a cloud is decoded; `retract()` takes back the last one kept when its
    cloud decodes empty or not at all."""

    def __call__(self, stamp_ns: int, pose: np.ndarray, index: int, /) -> bool: ...
    def retract(self) -> None: ...


class KeyframeFilter:
    """A keyframer as the keep filter of `sync.posed_scans`: keyframing before decoding, so the
    clouds between keyframes are never decoded; a kept cloud that decodes empty is retracted."""

    def __init__(self, keyframer: Keyframer) -> None:
        self.keyframer = keyframer
        self.asked = 0  # clouds offered (placed on their pose)

    def __call__(self, stamp_ns: int, pose: np.ndarray, index: int, /) -> bool:
        self.asked += 1
        return self.keyframer.accept(stamp_ns, pose, index) is not None

    def retract(self) -> None:
        self.keyframer.retract()
