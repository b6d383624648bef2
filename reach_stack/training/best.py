"""The bar an evaluation must clear to replace a run's best.pt."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class BestBar:
    """best.pt's score: the success rate to beat, and the success threshold [m] the run must be at or below
    to replace it (a best.pt judged at a tighter threshold than the run's is kept until the run tightens to
    it). Tightening the threshold resets the score: "best" is judged at the tightest threshold reached."""

    success: float = -1.0
    kept_above_m: float = math.inf

    def beats(self, success: float, threshold_m: float) -> bool:
        """Whether an evaluation with `success` at `threshold_m` [m] replaces best.pt."""
        return success > self.success and threshold_m <= self.kept_above_m

    def tightened(self) -> None:
        """The curriculum tightened the threshold: any success replaces best.pt next."""
        self.success = -1.0
