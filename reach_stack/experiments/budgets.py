"""Training budgets of the experiments: the full runs and the `--quick` smoke runs.

Quick budgets only prove the pipeline end to end (a few hundred env steps, a tiny replay): their
DRL numbers are not results and the report labels them so.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from reach_stack.train import TrainConfig

FULL_AGENT: Mapping[str, Any] = {"num_threads": 1, "aux_weight": 0.0}
"""AgentConfig overrides of the full runs. aux_weight is pinned at 0: the reported experiments run
without the auxiliary loss that the `fast` preset has on, and a job trained with other settings is rerun."""

PINNED_AGENT: Mapping[str, Any] = {"ema_decay": 0.0}
"""AgentConfig fields every experiment run keeps at the value the reported results were made with,
whatever the `fast` preset says. Unlike FULL_AGENT they are not in the job parameters (which would
change every job's parameters, and so judge every finished result stale): they are applied when a run
is defined, so a finished run's stored settings still match. `fast` averages its weights
(ema_decay 0.9998); every experiment runs without the average."""

QUICK_AGENT: Mapping[str, Any] = {"learning_starts": 50, "batch_size": 8, "replay_capacity": 2000,
                                  "epsilon_decay_steps": 200, "num_threads": 1, "aux_weight": 0.0}
"""AgentConfig overrides that let a run of a few hundred steps update at all (aux pinned as in the full runs)."""


@dataclass(frozen=True)
class TrainBudget:
    """Env steps of one training run and how often it logs, evaluates and saves (all in env steps)."""

    steps: int
    epoch_steps: int = 500
    eval_every_steps: int = 2_500
    eval_episodes: int = 1
    checkpoint_every_steps: int = 2_500
    agent: Mapping[str, Any] = field(default_factory=lambda: dict(FULL_AGENT))

    @property
    def agent_overrides(self) -> dict[str, Any]:
        """The AgentConfig overrides a run of this budget trains with: the pinned fields, then `agent`."""
        return {**PINNED_AGENT, **self.agent}

    def train_config(self, **fields: Any) -> TrainConfig:
        """A TrainConfig with this budget and the given run fields (robot, seed, link_scale, ...)."""
        counts = {k: v for k, v in self.to_dict().items() if k != "agent"}
        return TrainConfig(**counts, save_replay=False, **fields)

    def to_dict(self) -> dict[str, Any]:
        """Plain form, kept in job parameters (so a job's result says what budget made it)."""
        return {**{f.name: getattr(self, f.name) for f in fields(self)}, "agent": dict(self.agent)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainBudget:
        """Inverse of `to_dict`."""
        return cls(**{**data, "agent": dict(data.get("agent", {}))})


def quick_budget(steps: int = 300) -> TrainBudget:
    """A smoke-test budget: `steps` env steps, epochs of one 75-step episode, one evaluation at the end."""
    return TrainBudget(steps=steps, epoch_steps=75, eval_every_steps=steps, eval_episodes=1,
                       checkpoint_every_steps=steps, agent=QUICK_AGENT)
