"""The success-threshold curriculum: an epoch whose training episodes mostly succeed tightens the threshold."""

from __future__ import annotations

from dataclasses import dataclass

CURRICULUM_PROMOTE = 0.8  # an epoch with this training success rate tightens the threshold ...
CURRICULUM_FACTOR = 0.8  # ... by this factor, down to the final threshold


def next_threshold_m(current_m: float, final_m: float | None, epoch_success_rate: float) -> float:
    """The success threshold [m] after an epoch: tightened by CURRICULUM_FACTOR (not below `final_m`) when the
    epoch's training success rate reached CURRICULUM_PROMOTE, else unchanged (and always without a curriculum,
    `final_m` None)."""
    if final_m is None or not epoch_success_rate >= CURRICULUM_PROMOTE:  # NaN: no episode ended
        return current_m
    return max(final_m, current_m * CURRICULUM_FACTOR)


@dataclass
class ThresholdCurriculum:
    """The current success threshold [m] of a run, from its start threshold toward `final_m` (None: fixed)."""

    threshold_m: float
    final_m: float | None = None

    @property
    def at_final(self) -> bool:
        """Whether the threshold is the final one (always, without a curriculum)."""
        return self.final_m is None or self.threshold_m <= self.final_m

    def after_epoch(self, epoch_success_rate: float, full_epoch: bool) -> float | None:
        """The tightened threshold [m] after an epoch, or None when it stays. A partial epoch (the first
        after resuming mid-epoch) has too few episodes to judge on: it never tightens."""
        if not full_epoch:
            return None
        tightened = next_threshold_m(self.threshold_m, self.final_m, epoch_success_rate)
        if tightened >= self.threshold_m:
            return None
        self.threshold_m = tightened
        return tightened
