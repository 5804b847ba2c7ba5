"""One transform over time, grown while a log streams by, and its interpolation."""

from __future__ import annotations

import numpy as np

from sgpr_logs.errors import PoseError
from sgpr_logs.records import PoseSample
from sgpr_logs.transforms import interpolate_pose, pose_matrix


class PoseTrack:
    """One transform parent <- child over time (a single static sample is valid at all times).

    Samples may be appended while a log streams by (`append`); the track answers `at` for the
    samples it holds so far. Interpolation is between the two neighbouring samples (linear
    translation; rotation the same slerp as scipy's `Slerp` on that interval), so appending never
    rebuilds anything but the arrays' tail.
    """

    def __init__(
        self,
        parent: str,
        child: str,
        stamps_ns: np.ndarray,
        translations: np.ndarray,
        quaternions: np.ndarray,
        *,
        static: bool = False,
        source: str = "",
        allow_empty: bool = False,
    ) -> None:
        self.parent, self.child, self.static, self.source = parent, child, static, source
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        values = np.empty((stamps.size, 7), dtype=np.float64)
        values[:, :3] = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
        values[:, 3:] = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
        self._stamps, self._values, self._n = stamps.copy(), values, stamps.size
        self._unsorted = True
        self._settle()
        if self._n == 0 and not allow_empty:
            raise PoseError(f"no samples for {parent} -> {child}", topic=source or None)

    @classmethod
    def empty(cls, parent: str, child: str, *, source: str = "") -> PoseTrack:
        """A track to `append` to."""
        return cls(
            parent, child, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)), source=source, allow_empty=True
        )

    def append(self, stamp_ns: int, translation, quaternion_xyzw, *, static: bool = False) -> None:
        n = self._n
        last = int(self._stamps[n - 1]) if n else None
        if last is not None and stamp_ns == last and not self._unsorted:
            n -= 1  # a repeated stamp: the sample written last wins
        elif last is not None and stamp_ns < last:
            self._unsorted = True  # out of order: sorted once, when next asked
        if n >= self._stamps.size:
            grow = max(16, 2 * self._stamps.size)
            self._stamps = np.resize(self._stamps, grow)
            self._values = np.resize(self._values, (grow, 7))
        self._stamps[n] = stamp_ns
        self._values[n, :3] = translation
        self._values[n, 3:] = quaternion_xyzw
        self._n = n + 1
        self.static = self.static or static

    def _settle(self) -> None:
        """Sort by stamp; of repeated stamps keep the sample written last (Slerp needs strict order).
        In place, keeping the arrays' room, so samples arriving out of order now and then cost one
        nearly-sorted sort each time the track is next asked, not a copy per sample."""
        if not self._unsorted:
            return
        stamps = self._stamps[: self._n]
        order = np.argsort(stamps, kind="stable")
        sorted_stamps = stamps[order]
        last_of_run = np.ones(sorted_stamps.shape[0], dtype=bool)
        last_of_run[:-1] = sorted_stamps[1:] != sorted_stamps[:-1]
        idx = order[last_of_run]
        n = idx.size
        self._values[:n] = self._values[: self._n][idx]
        self._stamps[:n] = stamps[idx]
        self._n = n
        self._unsorted = False

    @property
    def stamps(self) -> np.ndarray:
        self._settle()
        return self._stamps[: self._n]

    @property
    def translations(self) -> np.ndarray:
        self._settle()
        return self._values[: self._n, :3]

    @property
    def quaternions(self) -> np.ndarray:
        self._settle()
        return self._values[: self._n, 3:]

    @property
    def start_ns(self) -> int:
        return int(self.stamps[0])

    @property
    def end_ns(self) -> int:
        if self._unsorted:  # the newest stamp, without sorting for it
            return int(self._stamps[: self._n].max())
        return int(self._stamps[self._n - 1])

    def __len__(self) -> int:
        self._settle()
        return self._n

    def at(self, stamp_ns: int, tolerance_ns: int) -> np.ndarray | None:
        """T_parent_child at the stamp; None when outside the range by more than the tolerance."""
        stamps = self.stamps
        if stamps.size == 0:
            return None
        v = self._values
        if self.static:
            return pose_matrix(v[self._n - 1, :3], v[self._n - 1, 3:])
        if stamp_ns <= stamps[0]:
            if stamps[0] - stamp_ns > tolerance_ns:
                return None
            return pose_matrix(v[0, :3], v[0, 3:])
        if stamp_ns >= stamps[-1]:
            if stamp_ns - stamps[-1] > tolerance_ns:
                return None
            return pose_matrix(v[self._n - 1, :3], v[self._n - 1, 3:])
        i = int(np.searchsorted(stamps, stamp_ns, side="right"))
        t_a, t_b = stamps[i - 1], stamps[i]
        w = float(stamp_ns - t_a) / float(t_b - t_a)
        return interpolate_pose(v[i - 1, :3], v[i - 1, 3:], v[i, :3], v[i, 3:], w)


def add_sample(track: PoseTrack, s: PoseSample) -> None:
    track.append(int(s.stamp_ns), s.translation, s.rotation_xyzw, static=s.is_static)
    track.source = track.source or s.topic
