"""One policy for NaN and inf in actions and observations, shared by every importer.

A NaN in an action or a joint reading silently poisons the normalisation statistics and every
gradient of a policy trained on it, so an import refuses it by default, naming where it is.
`on_nonfinite: keep` (`--on-nonfinite keep`) stores such values as they are; the import
report then counts them per array. Values are checked as stored, after the cast to float32,
so a float64 beyond float32's range (which becomes inf) counts too.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np

from pipeline.errors import SourceError

POLICIES = ("fail", "keep")
HOW_TO_KEEP = "pass --on-nonfinite keep (on_nonfinite: keep) to store such values"


class NonFinite:
    """Checks arrays on their way into a store; counts what `keep` let through."""

    def __init__(self, policy: str) -> None:
        if policy not in POLICIES:
            raise ValueError(f"unknown non-finite policy {policy!r}")
        self.policy = policy
        self.counts: Counter[str] = Counter()

    def check(self, key: str, values: np.ndarray, where: Callable[[int], str]) -> None:
        """`where(row)` names the place of the first bad row (file, episode, step)."""
        if values.dtype.kind not in "fc" or values.size == 0:
            return
        bad = ~np.isfinite(values)
        if not bad.any():
            return
        if self.policy == "fail":
            row = int(np.argwhere(bad)[0][0]) if values.ndim else 0
            raise SourceError(
                f"{where(row)}: {key} holds NaN or inf (or a value beyond float32's range); "
                f"{HOW_TO_KEEP}"
            )
        self.counts[key] += int(bad.sum())

    def report(self) -> dict[str, int]:
        """Non-finite values stored, per array (empty when none, or with `fail`)."""
        return dict(sorted(self.counts.items()))
