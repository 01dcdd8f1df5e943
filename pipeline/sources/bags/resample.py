"""Resampling interleaved, timestamped streams onto one fixed-rate grid.

Kept apart from the reading of bags because the alignment rule (latest sample at or before each
grid time, no look-ahead, a tolerance that makes gaps, bounded memory) is the subtle part of a
bag import and is pure Python: it knows nothing of bags or messages and is tested on its own.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Sequence
from typing import Any


class GapError(Exception):
    """A grid frame whose stream `role` was `age` ns stale at grid time `t` (on_gap: fail)."""

    def __init__(self, role: str, t: int, age: int) -> None:
        super().__init__(role, t, age)
        self.role, self.t, self.age = role, t, age


class Aligner:
    """Latest sample at or before each grid time, per stream, frames out in grid order.

    Streams arrive interleaved in reading (log) order and each is assumed ordered on its own
    clock. Grid time g is final for a stream once it has a sample after g, or once the reading
    position has passed g by the stream's largest delay so far (log time - its clock) plus
    `slack`: a stalled stream holds frames back for that long, never for the rest of the bag.
    One sample per grid interval is kept, so memory is bounded by the streams' skew.
    The grid runs from `t0` to the last sample of any stream; a run of stale frames is counted
    (or raised) once a later valid frame or the end of the grid confirms it.
    """

    def __init__(
        self,
        roles: Sequence[str],
        t0: int,
        period: int,
        tolerance: int,
        *,
        slack: int = 0,
        fail_on_gap: bool = False,
    ) -> None:
        self.roles = list(roles)
        self.t0, self.period, self.tol, self.slack = t0, period, tolerance, slack
        self.fail_on_gap = fail_on_gap
        self.hist: dict[str, deque[tuple[int, Any]]] = {r: deque() for r in self.roles}
        self.seen: dict[str, int] = {}
        self.delay: dict[str, int] = {}
        self.k = 0  # next grid index to decide
        self.frames = 0
        self.dropped = 0
        self.gap_start: int | None = None  # first index of the current run of stale frames
        self.first_gap: GapError | None = None  # of the current run
        self.any_gap: GapError | None = None  # the first ever, for messages
        self.backwards: Counter[str] = Counter()
        self.late: Counter[str] = Counter()

    def grid(self, k: int) -> int:
        return self.t0 + k * self.period

    def _slots(self, t: int) -> int:
        """How many grid times are at or before t."""
        return 0 if t < self.t0 else (t - self.t0) // self.period + 1

    def push(self, role: str, t: int, now: int, value: Any) -> list[tuple[int, dict[str, Any]]]:
        """Add a sample at time t (read at log time `now`); return the frames it completes."""
        hist = self.hist[role]
        if hist and t < hist[-1][0]:
            self.backwards[role] += 1
            return []
        if self.k and t <= self.grid(self.k - 1):
            self.late[role] += 1
        if hist and self._slots(t - 1) == self._slots(hist[-1][0] - 1):
            hist[-1] = (t, value)  # no grid time in between: the older sample is never used
        else:
            hist.append((t, value))
        self.seen[role] = t
        self.delay[role] = max(self.delay.get(role, now - t), now - t)
        return self._drain(now)

    def _first_slot_at(self, t: int) -> int:
        """Index of the first grid time at or after t."""
        return 0 if t <= self.t0 else -(-(t - self.t0) // self.period)

    def finish(self) -> list[tuple[int, dict[str, Any]]]:
        """All samples are in: decide the rest of the grid, up to the last sample."""
        if len(self.seen) < len(self.roles):
            return []
        end = max(self.seen.values())
        limit = self._slots(end)
        out = []
        while self.k < limit:
            out += self._decide(self.grid(self.k), limit)
        if self.gap_start is not None:  # gaps before the end are real; after it, no grid
            self._confirm(min(self.k, self._slots(end)) - self.gap_start)
        return out

    def _drain(self, now: int) -> list[tuple[int, dict[str, Any]]]:
        out: list[tuple[int, dict[str, Any]]] = []
        if len(self.seen) < len(self.roles):
            return out
        # Grid time g is decided once every stream has a later sample or any sample still to
        # come would be late: g < max(seen, now - delay - slack) for every stream.
        horizon = min(max(self.seen[r], now - self.delay[r] - self.slack) for r in self.roles)
        limit = self._slots(horizon - 1)
        while self.k < limit:
            out += self._decide(self.grid(self.k), limit)
        return out

    def _decide(self, g: int, limit: int) -> list[tuple[int, dict[str, Any]]]:
        """Decide grid time g (index k). A run of frames that cannot change (before a stream's
        first sample, or stale until some stream's next sample) is decided at once, up to
        `limit`: a bag with a jump of years in its stamps costs one step, not billions."""
        self.k += 1
        values: dict[str, Any] = {}
        stale: GapError | None = None
        for r in self.roles:
            hist = self.hist[r]
            while len(hist) > 1 and hist[1][0] <= g:
                hist.popleft()
            if not hist or hist[0][0] > g:  # a stream has nothing yet: before the grid starts
                if hist:
                    self.k = max(self.k, min(limit, self._first_slot_at(hist[0][0])))
                return []
            t, values[r] = hist[0]
            if stale is None and g - t > self.tol:
                stale = GapError(r, g, g - t)
        if stale is not None:
            if self.gap_start is None:
                self.gap_start, self.first_gap = self.k - 1, stale
                self.any_gap = self.any_gap or stale
            upcoming = [h[1][0] for h in self.hist.values() if len(h) > 1]
            until = self._first_slot_at(min(upcoming)) if upcoming else limit
            self.k = max(self.k, min(limit, until))
            return []
        if self.gap_start is not None:
            self._confirm(self.k - 1 - self.gap_start)
        self.frames += 1
        return [(g, values)]

    def _confirm(self, n: int) -> None:
        if n > 0:
            if self.fail_on_gap and self.first_gap is not None:
                raise self.first_gap
            self.dropped += n
        self.gap_start = self.first_gap = None
