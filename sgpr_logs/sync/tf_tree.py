"""The TF frames of a log as a tree: transforms between any two connected frames at a stamp."""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np

from sgpr_logs.errors import PoseError
from sgpr_logs.records import PoseSample
from sgpr_logs.sync.track import PoseTrack, add_sample
from sgpr_logs.transforms import invert

log = logging.getLogger(__name__)


class TfTree:
    """TF frames as a tree (each child has one parent); transforms between any two connected frames.

    Built whole (`from_samples`) or grown while a log streams by (`add`, then `settle` at the end,
    which settles two-parent conflicts with the final sample counts and warns once)."""

    def __init__(self, tracks: Iterable[PoseTrack] = ()) -> None:
        self._tracks: dict[tuple[str, str], PoseTrack] = {}
        for tr in tracks:
            self._tracks[(tr.parent, tr.child)] = tr
        self.edges: dict[str, PoseTrack] = {}
        self._link(warn=True)

    def _link(self, warn: bool) -> None:
        self.edges = {}
        for tr in self._tracks.values():
            prev = self.edges.get(tr.child)
            if prev is not None and prev.parent != tr.parent:
                keep = tr if len(tr) > len(prev) else prev
                if warn:
                    log.warning(
                        "TF frame %s has two parents (%s, %s); using %s",
                        tr.child,
                        prev.parent,
                        tr.parent,
                        keep.parent,
                    )
                tr = keep
            self.edges[tr.child] = tr

    def add(self, s: PoseSample) -> None:
        if not s.parent_frame or not s.child_frame or s.parent_frame == s.child_frame:
            return
        key = (s.parent_frame, s.child_frame)
        track = self._tracks.get(key)
        if track is None:
            track = self._tracks[key] = PoseTrack.empty(*key)
            add_sample(track, s)
            self._link(warn=False)
        else:
            add_sample(track, s)

    def settle(self) -> None:
        self._link(warn=True)

    @classmethod
    def from_samples(cls, samples: Iterable[PoseSample]) -> TfTree:
        tree = cls()
        for s in samples:
            tree.add(s)
        tree.settle()
        return tree

    @property
    def frames(self) -> set[str]:
        return set(self.edges) | {t.parent for t in self.edges.values()}

    def path_to_root(self, frame: str) -> list[str]:
        out = [frame]
        while out[-1] in self.edges:
            nxt = self.edges[out[-1]].parent
            if nxt in out:
                raise PoseError(f"TF frames form a cycle through {nxt}")
            out.append(nxt)
        return out

    def root_of(self, frame: str) -> str:
        return self.path_to_root(frame)[-1]

    def _up(self, chain: list[str], stamp_ns: int, tol_ns: int) -> np.ndarray | None:
        """T_top_bottom along chain [bottom, ..., top]."""
        T = np.eye(4)
        for child in chain[:-1]:
            step = self.edges[child].at(stamp_ns, tol_ns)
            if step is None:
                return None
            T = step @ T
        return T

    def connected(self, a: str, b: str) -> bool:
        return self.root_of(a) == self.root_of(b)

    def transform(self, target: str, source: str, stamp_ns: int, tol_ns: int) -> np.ndarray | None:
        """T_target_source at the stamp; None when a link is out of its time range.

        Raises PoseError when the frames are not connected."""
        if target == source:
            return np.eye(4)
        up_s = self.path_to_root(source)
        up_t = self.path_to_root(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise PoseError(f"TF has no chain between {target} and {source}")
        T_c_s = self._up(up_s[: up_s.index(common) + 1], stamp_ns, tol_ns)
        T_c_t = self._up(up_t[: up_t.index(common) + 1], stamp_ns, tol_ns)
        if T_c_s is None or T_c_t is None:
            return None
        return invert(T_c_t) @ T_c_s

    def links(self, a: str, b: str) -> list[PoseTrack]:
        """The TF edges on the chain between two connected frames (none when a == b)."""
        if a == b:
            return []
        up_a, up_b = self.path_to_root(a), self.path_to_root(b)
        common = next(f for f in up_b if f in set(up_a))
        return [self.edges[c] for c in up_a[: up_a.index(common)] + up_b[: up_b.index(common)]]

    def chain_range(self, target: str, source: str) -> tuple[int, int] | None:
        """The stamps at which every dynamic link between the frames has samples."""
        links = [f for f in self.path_to_root(source) if f in self.edges]
        links += [f for f in self.path_to_root(target) if f in self.edges]
        dyn = [self.edges[f] for f in set(links) if not self.edges[f].static]
        if not dyn:
            return None
        return max(t.start_ns for t in dyn), min(t.end_ns for t in dyn)
