"""One training run inside an experiment job: train (or resume), optionally from given weights, then
measure the greedy policy's final error and keep the reward curve.

A run's *definition* is its resolved settings (train, agent and env config, defaults and preset
filled in). A job's parameters name a budget's preset version and overrides, not the defaults, so a
changed default (or a preset's values differing from what the run stored) would otherwise resume or skip
runs of other settings: `is_current` compares the run folder's stored definition with the one the job
would train now. How the run computes (threads, precision, memory format: its `policies.runtime.RuntimeConfig`)
is not part of it: that changes results only by float rounding and is chosen per CPU.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from policies.policy import Policy
from policies.presets import AgentConfig
from policies.runtime import RuntimeConfig, split_agent_fields
from reach_stack.env import ReachConfig, ReachEnv
from reach_stack.experiments.errors import JobInterruptedError
from reach_stack.experiments.grid import as_json
from reach_stack.rollout import rollout
from reach_stack.runs import RunFolder
from reach_stack.targets import TargetConfig
from reach_stack.train import TrainConfig, Trainer, reach_config, resolve_agent_config, stored_train_config

log = logging.getLogger(__name__)

TRAIN_DIR = "train"
ROLLOUT_SEED = 7_000_001  # the greedy rollout's episode seed (fixed targets do not depend on it)


def run_definition(config: TrainConfig, agent_overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The resolved settings a run of `config` with `agent_overrides` trains with (plain JSON types)."""
    return as_json({"train": asdict(config), "agent": resolve_agent_config(config, agent_overrides).to_dict(),
                    "env": asdict(reach_config(config))})


def stored_definition(train_dir: Path) -> dict[str, Any] | None:
    """The definition a run folder was created with, fields added since then filled with their defaults
    and a bare preset name stored before names were versioned read as the version its stored agent
    settings match (`train.stored_train_config`), runtime fields an older agent section holds left out
    (`policies.runtime.split_agent_fields`); None when the folder has no readable config.json (or
    one this version cannot read)."""
    try:
        stored = json.loads((Path(train_dir) / "config.json").read_text())
        env = dict(stored["env"])
        env["target"] = TargetConfig(**env["target"])
        agent, _ = split_agent_fields(stored["agent"])
        return as_json({"train": asdict(stored_train_config(stored["train"], agent)),
                        "agent": AgentConfig(**agent).to_dict(), "env": asdict(ReachConfig(**env))})
    except (OSError, ValueError, KeyError, TypeError):
        return None


def is_current(config: TrainConfig, agent_overrides: Mapping[str, Any], run_dir: Path) -> bool:
    """Whether the training run in job folder `run_dir` was made with the settings it would get now."""
    return stored_definition(Path(run_dir) / TRAIN_DIR) == run_definition(config, agent_overrides)


RunFn = Callable[[Mapping[str, Any]], tuple[TrainConfig, Mapping[str, Any], RuntimeConfig]]
"""Job parameters -> (the TrainConfig, the agent overrides, the runtime config) of the job's training run."""


def run_is_current(run: RunFn, params: Mapping[str, Any], run_dir: Path, jobs_root: Path) -> bool:
    """A job check (`grid.CheckFn`, as `functools.partial(run_is_current, run)`): whether the job's
    training run was made with the settings `run(params)` gives now."""
    config, agent_overrides, _ = run(params)
    return is_current(config, agent_overrides, run_dir)


def greedy_rollout(env: ReachEnv, policy: Policy, seed: int = ROLLOUT_SEED) -> dict[str, Any]:
    """One episode of `policy`: final and closest distance [cm], steps, success, the distance path [cm]."""
    episode = rollout(env, policy, seed)
    path = episode.distances_m
    return {"final_distance_cm": 100 * float(path[-1]), "min_distance_cm": 100 * float(min(path)),
            "steps": episode.steps, "success": episode.success,
            "path_cm": [round(100 * float(d), 3) for d in path]}


def reward_curve(trainer: Trainer) -> list[dict[str, float | None]]:
    """Per epoch: env step, epoch, average episode return and training success rate (metrics.csv)."""
    keys = ("step", "epoch", "avg_episode_return", "success_rate")
    return [{k: _float(row.get(k)) for k in keys} for row in trainer.metrics.rows()]


def _float(text: Any) -> float | None:
    """A CSV cell as a float; None for an empty or NaN cell (JSON has no NaN)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        return None
    return value if np.isfinite(value) else None


def train_and_measure(config: TrainConfig, agent_overrides: Mapping[str, Any], runtime: RuntimeConfig,
                      run_dir: Path, init_weights: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Train `config` with `agent_overrides`, computing as `runtime` says, in `run_dir/train` (resumed when a
    run is already there) and measure it.

    A run folder made with other settings (`is_current`) is cleared and trained again.
    `init_weights` (a state dict) starts a fresh run from those weights (a fine-tune). Returns the
    run's numbers: env steps, wall times [s], last evaluation, greedy rollout, reward curve.
    Raises JobInterruptedError when the training was interrupted before its step budget.
    """
    train_dir = Path(run_dir) / TRAIN_DIR
    resume = (train_dir / "config.json").is_file()
    if resume and not is_current(config, agent_overrides, run_dir):  # never resume into other settings
        log.warning("%s was trained with other settings (a changed default or preset): starting it again",
                    train_dir)
        resume = False
    elif resume and not RunFolder(train_dir).training_state.is_file():
        resume = False  # stopped before its first checkpoint: nothing to resume (and a fine-tune keeps init_weights)
    if not resume and train_dir.exists():
        shutil.rmtree(train_dir)
    trainer = Trainer(config, train_dir, resume=resume, agent_overrides=dict(agent_overrides),
                      runtime=runtime, progress=False)
    try:
        if init_weights is not None and not resume:
            trainer.agent.load_weights(init_weights)
        result = trainer.run_training()
        if result.interrupted:  # a result.json now would mark a half-trained job as finished
            raise JobInterruptedError(f"training stopped at step {result.env_steps} of {config.steps}; "
                                      "its checkpoint is saved and rerunning the sweep resumes it")
        final = greedy_rollout(trainer.eval_env, trainer.policy())
        curve = reward_curve(trainer)
    finally:
        trainer.close()
    return {"env_steps": result.env_steps, "wall_s": round(result.wall_s, 2),
            "train_wall_s": round(result.train_wall_s, 2), "last_eval": result.last_eval,
            "best_success": result.best_success, "rollout": final, "curve": curve,
            "checkpoint": str(trainer.run.latest_checkpoint)}
