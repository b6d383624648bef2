"""Training budgets of the experiments: the full runs and the `--quick` smoke runs.

A budget names the preset version its runs train with (`fast-v1`: no auxiliary loss, no weight average),
so a newer `fast` never changes what an experiment runs. Quick budgets only prove the pipeline end to end
(a few hundred env steps, a tiny replay): their DRL numbers are not results and the report labels them so.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from policies.presets import get_preset
from policies.runtime import RuntimeConfig, split_agent_fields
from reach_stack.train import TrainConfig

EXPERIMENT_PRESET = "fast-v1"
"""The preset version every experiment run trains with (the reported results were made with it)."""

EXPERIMENT_ORACLE_STOP = True
"""The experiments reproduce the paper's protocol: an episode ends, as a success, when the simulator's true
distance falls below the threshold (its policies have no stop action). Their figures say so."""

FULL_AGENT: Mapping[str, Any] = {}
"""AgentConfig overrides of the full runs: none, the preset's values."""

EXPERIMENT_RUNTIME = RuntimeConfig(threads=1)
"""How every experiment run computes: one torch thread (several runs share the machine), the rest chosen per CPU."""

QUICK_AGENT: Mapping[str, Any] = {"learning_starts": 50, "batch_size": 8, "replay_capacity": 2000,
                                  "epsilon_decay_steps": 200}
"""AgentConfig overrides that let a run of a few hundred steps update at all."""

UNVERSIONED_PRESET = "fast-v1"
"""What a budget stored without a preset ran: `fast` with overrides of `aux_weight` 0 and (outside the
job parameters) `ema_decay` 0, which are fast-v1's own values (`stored_budget`)."""
_UNVERSIONED_PINS = ("aux_weight", "ema_decay")


@dataclass(frozen=True)
class TrainBudget:
    """Env steps of one training run and how often it logs, evaluates and saves (all in env steps), the
    preset version it trains with, its AgentConfig overrides and how its runs compute."""

    steps: int
    epoch_steps: int = 500
    eval_every_steps: int = 2_500
    eval_episodes: int = 1
    checkpoint_every_steps: int = 2_500
    agent: Mapping[str, Any] = field(default_factory=lambda: dict(FULL_AGENT))
    preset: str = EXPERIMENT_PRESET
    runtime: RuntimeConfig = EXPERIMENT_RUNTIME

    @property
    def agent_overrides(self) -> dict[str, Any]:
        """The AgentConfig overrides a run of this budget trains with."""
        return dict(self.agent)

    def train_config(self, **fields: Any) -> TrainConfig:
        """A TrainConfig with this budget and the given run fields (robot, seed, link_scale, ...)."""
        counts = {k: v for k, v in self.to_dict().items() if k not in ("agent", "runtime")}
        return TrainConfig(**counts, save_replay=False, terminate_on_success=EXPERIMENT_ORACLE_STOP,
                           heldout_episodes=0, **fields)

    def to_dict(self) -> dict[str, Any]:
        """Plain form, kept in job parameters (so a job's result says what budget made it)."""
        return {**{f.name: getattr(self, f.name) for f in fields(self)}, "agent": dict(self.agent),
                "runtime": self.runtime.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainBudget:
        """Inverse of `to_dict` (a stored budget without a preset is read by `stored_budget`)."""
        data = stored_budget(data)
        return cls(**{**data, "agent": dict(data["agent"]), "runtime": RuntimeConfig.from_dict(data["runtime"])})


def stored_budget(data: Mapping[str, Any]) -> dict[str, Any]:
    """A budget's plain form as `to_dict` writes it, from a result.json's job parameters.

    Results stored before budgets named their preset hold no `preset` and pin `aux_weight` 0 in `agent`:
    they ran UNVERSIONED_PRESET, so they read as that preset without the overrides that equal its own
    values. Their run folders' stored settings are still checked against it (`training.is_current`):
    this maps the parameters' shape, it never lets other settings pass. Results without a `runtime` keep
    its settings in `agent` (`num_threads`...: `policies.runtime.split_agent_fields`); they read as that
    runtime.
    """
    agent, legacy = split_agent_fields(data.get("agent", {}))
    runtime = dict(data["runtime"]) if "runtime" in data else legacy.to_dict()
    if "preset" in data:
        return {**data, "agent": agent, "runtime": runtime}
    base = get_preset(UNVERSIONED_PRESET)
    agent = {k: v for k, v in agent.items() if not (k in _UNVERSIONED_PINS and v == getattr(base, k))}
    return {**data, "agent": agent, "preset": UNVERSIONED_PRESET, "runtime": runtime}


def stored_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """A job's stored parameters with their budget (`budget`, when it has one) read by `stored_budget`:
    the `grid.Job.stored_params` of every experiment job."""
    if not isinstance(params.get("budget"), Mapping):
        return dict(params)
    return {**params, "budget": stored_budget(params["budget"])}


def quick_budget(steps: int = 300) -> TrainBudget:
    """A smoke-test budget: `steps` env steps, epochs of one 75-step episode, one evaluation at the end."""
    return TrainBudget(steps=steps, epoch_steps=75, eval_every_steps=steps, eval_episodes=1,
                       checkpoint_every_steps=steps, agent=QUICK_AGENT)
