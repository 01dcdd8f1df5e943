"""The resampler alone: bounded memory, gaps dropped only once confirmed, disorder counted."""

from __future__ import annotations

from pipeline.sources.bags.resample import Aligner
from tests.sources.bag_helpers import NS


def test_aligner_memory_stays_bounded_by_the_grid():
    al = Aligner(["a", "b"], t0=0, period=NS // 10, tolerance=NS // 4)
    frames, peak = 0, 0
    for k in range(20_000):  # 'a' at 200 Hz for 100 s; 'b' stops after 1 s
        t = k * NS // 200
        frames += len(al.push("a", t, t, k))
        if k % 20 == 0 and t < NS:
            frames += len(al.push("b", t, t, k))
        peak = max(peak, len(al.hist["a"]), len(al.hist["b"]))
    frames += len(al.finish())
    assert peak <= 4
    # b's last sample is at 0.9 s: grid times 0.0 .. 1.1 s are valid, the rest of 100 s stale
    assert frames == 12 and al.dropped == 1000 - 12


def test_aligner_drops_only_confirmed_gaps_and_counts_disorder():
    al = Aligner(["a", "b"], t0=0, period=10, tolerance=15)
    out = []
    for t in range(0, 100, 5):
        out += al.push("a", t, t, t)
        if t < 30 or t >= 70:
            out += al.push("b", t, t, t)
    out += al.push("b", 1, 200, "old")  # backwards on its own clock: ignored
    out += al.finish()
    assert [g for g, _ in out] == [0, 10, 20, 30, 40, 70, 80, 90]
    assert al.dropped == 2 and al.backwards["b"] == 1
