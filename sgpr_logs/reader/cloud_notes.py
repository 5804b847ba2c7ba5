"""Warnings about what decoding a cloud had to leave out, once per topic of a log.

A driver that pads `data` past its layout or writes garbage coordinates does it in every cloud:
one warning per topic (with the first cloud's figures) says so without flooding the output.
NaN rows are not reported: organised clouds mark every missing return that way.
"""

from __future__ import annotations

import logging

from sgpr_logs.reader.pointcloud2 import MAX_COORD_M, DecodedCloud

log = logging.getLogger(__name__)


class CloudNotes:
    """Per log: the topics already warned about, by kind."""

    def __init__(self, path: object) -> None:
        self.path = path
        self._warned: set[tuple[str, str]] = set()

    def _first(self, topic: str, kind: str) -> bool:
        if (topic, kind) in self._warned:
            return False
        self._warned.add((topic, kind))
        return True

    def note(self, topic: str, index: int, cloud: DecodedCloud) -> None:
        if cloud.extra_bytes and self._first(topic, "extra"):
            log.warning(
                "%s: %s cloud %d: data holds %d bytes more than its layout (height x row_step); "
                "read the layout's part, ignored the rest (a wrong width or height in the driver?) "
                "(warned once per topic)",
                self.path,
                topic,
                index,
                cloud.extra_bytes,
            )
        if cloud.out_of_range and self._first(topic, "range"):
            log.warning(
                "%s: %s cloud %d: %d points farther than %g m from the sensor dropped as invalid, like NaN "
                "points (no LiDAR return lies that far: a driver's garbage or no-return value; a "
                "cloud in a georeferenced frame is not supported) (warned once per topic)",
                self.path,
                topic,
                index,
                cloud.out_of_range,
                MAX_COORD_M,
            )
