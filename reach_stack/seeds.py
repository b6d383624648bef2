"""Episode seed streams, disjoint by construction: training episodes, training-time evaluation, the final
held-out evaluation and the CLI's defaults never share an episode seed (a benchmark's runs draw from their
run seed's streams).

An episode seed is one integer that `ReachEnv.reset(seed=...)` turns into its target. A stream's seeds are
`purpose << 56 | run_seed << 32 | index`: the purpose code in the top byte, the run seed in the next 24
bits and the episode index in the low 32. Two streams with a different purpose or run seed differ in those
bits, so they cannot collide, and any seed says which stream it belongs to (`stream_of`). (A numpy
`SeedSequence` per purpose would give the same disjointness only with high probability, and its seeds do
not name their stream.) Seeds below 2**32 (purpose 0) are *explicit*: a `--seed S` given on the command
line means the episodes S, S + 1, ..., as it always has, so documented seed sets keep their episodes.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from reach_stack.errors import ReachError

RUN_SEED_BITS, INDEX_BITS = 24, 32
MAX_RUN_SEED = 2**RUN_SEED_BITS - 1
MAX_INDEX = 2**INDEX_BITS - 1


class Purpose(enum.IntEnum):
    """What a stream's episodes are for (the code is the seed's top byte; 0: explicit seeds)."""

    EXPLICIT = 0
    TRAIN = 1  # training episodes
    TRAIN_EVAL = 2  # evaluations during training (best.pt, the goal, the curves)
    HELDOUT = 3  # the final evaluation a training run reports, after training stops
    CLI = 4  # the defaults of `eval`, `deploy` and `demo` when no --seed is given
    TRANSFER = 5  # the transfer experiment's deployed episodes (reach_stack.experiments.transfer)


@dataclass(frozen=True)
class SeedStream:
    """The episode seeds of one purpose and run seed: `seed(i)` is episode i's. Explicit streams
    (`Purpose.EXPLICIT`) start at `run_seed` and count up (`explicit`).

    Raises ReachError for a run seed outside 0..2**24-1 (explicit: 0..2**32-1) or a negative index.
    """

    purpose: Purpose
    run_seed: int = 0

    def __post_init__(self) -> None:
        limit = MAX_INDEX if self.purpose is Purpose.EXPLICIT else MAX_RUN_SEED
        if not 0 <= self.run_seed <= limit:
            raise ReachError(f"a seed must be in 0..{limit}, got {self.run_seed}")

    @classmethod
    def explicit(cls, first_seed: int) -> SeedStream:
        """The seeds `first_seed`, `first_seed + 1`, ... (what `--seed` gives)."""
        return cls(Purpose.EXPLICIT, first_seed)

    def seed(self, index: int) -> int:
        """Episode `index`'s seed."""
        if index < 0:
            raise ReachError(f"an episode index is >= 0, got {index}")
        if self.purpose is Purpose.EXPLICIT:
            return self.run_seed + index
        if index > MAX_INDEX:
            raise ReachError(f"a stream has {MAX_INDEX + 1} episodes, index {index} is past its end")
        return (int(self.purpose) << (RUN_SEED_BITS + INDEX_BITS)) | (self.run_seed << INDEX_BITS) | index

    def seeds(self, episodes: int) -> list[int]:
        """The first `episodes` seeds."""
        return [self.seed(i) for i in range(episodes)]

    def describe(self) -> str:
        """A short name: `heldout:0` (purpose and run seed) or `explicit:777` (the first seed)."""
        return f"{self.purpose.name.lower()}:{self.run_seed}"

    def to_dict(self) -> dict[str, int | str]:
        """Plain form for JSON reports: purpose name, run seed, the stream's name."""
        return {"purpose": self.purpose.name.lower(), "run_seed": self.run_seed, "name": self.describe()}


def stream_of(seed: int) -> tuple[Purpose, int, int]:
    """(purpose, run seed, index) of an episode seed; an explicit seed is (EXPLICIT, seed, 0)."""
    purpose = seed >> (RUN_SEED_BITS + INDEX_BITS)
    if purpose == 0:
        return Purpose.EXPLICIT, seed, 0
    return Purpose(purpose), (seed >> INDEX_BITS) & MAX_RUN_SEED, seed & MAX_INDEX



def training_overlap(seeds: list[int], run_seed: int, legacy_episodes: int | None = None) -> list[int]:
    """The seeds of `seeds` that a training run with `run_seed` trained on: its TRAIN stream, and for a run
    that drew its episodes as `run_seed + episode` (`legacy_episodes` of them, an upper bound) those too."""
    hits = [s for s in seeds if stream_of(s)[0] is Purpose.TRAIN and stream_of(s)[1] == run_seed]
    if legacy_episodes is not None:
        hits += [s for s in seeds if run_seed <= s < run_seed + legacy_episodes and s not in hits]
    return hits
