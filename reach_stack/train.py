"""Training a pixel DQN in simulation: the loop, evaluation cadence, checkpoints and resume.

Read top to bottom: `TrainConfig` (what a run is), `Trainer.run_training()` (act -> step ->
store and update -> log an epoch -> evaluate -> checkpoint), whose parts live in `reach_stack.training`: the
evaluation (`training.evaluation`), the threshold curriculum (`training.curriculum`), the best-checkpoint bar
(`training.best`) and the run clock (`training.clock`). Checkpoints and the training state are
written atomically every `checkpoint_every_steps`, so a run killed with SIGKILL resumes
from the last one; Ctrl-C and SIGTERM save before exiting. A resumed run starts a fresh episode.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hal.open_arm import ArmSpec, open_arm
from hal.sim.scene import check_camera_sees_home
from policies.agent import DQNAgent
from policies.checkpoint import (
    CheckpointMetadata,
    load_checkpoint,
    load_replay,
    load_training_state,
    read_training_metadata,
    save_checkpoint,
    save_replay,
    save_training_state,
)
from policies.errors import NonFiniteError, PolicyError
from policies.observation import Observation
from policies.policy import QNetworkPolicy
from policies.presets import AgentConfig, get_preset, resolve_preset_name, stored_preset_name
from policies.runtime import RuntimeConfig, split_agent_fields
from reach_stack.actions import make_action_set, with_stop
from reach_stack.env import ReachConfig, ReachEnv
from reach_stack.errors import ReachError
from reach_stack.evaluate import EvalResult
from reach_stack.plots import plot_reward_curve
from reach_stack.randomisation import get_randomisation, preset_randomisation, randomisation_record
from reach_stack.runs import LEGACY_REPLAY, CsvLog, RunFolder, replay_name
from reach_stack.seeds import MAX_RUN_SEED, Purpose, SeedStream
from reach_stack.training.best import BestBar
from reach_stack.training.clock import RunClock
from reach_stack.training.curriculum import CURRICULUM_FACTOR, CURRICULUM_PROMOTE, ThresholdCurriculum, next_threshold_m
from reach_stack.training.evaluation import evaluate_during_training, greedy_and_guarded
from reach_stack.training.warm_start import FINE_TUNE_EPSILON_START, warm_start
from robots.description import RobotDescription, scaled
from robots.user_robot import resolve_robot

log = logging.getLogger(__name__)

EPOCH_FIELDS = ["step", "epoch", "episodes", "avg_reward_per_step", "avg_episode_return", "success_rate",
                "final_distance_cm", "epsilon", "loss", "q_mean", "updates", "wall_s", "steps_per_s", "aux_loss"]
EVAL_FIELDS = ["step", "wall_s", "train_wall_s", "success_rate", "first_passage_rate", "final_distance_cm_mean",
               "final_distance_cm_median", "final_distance_cm_p90", "mean_return", "mean_episode_length",
               "success_threshold_cm", "online_success_rate", "online_final_distance_cm_mean",
               "guarded_success_rate", "guarded_final_distance_cm_mean"]
"""eval.csv columns. With `ema_decay` the policy evaluated is the weight average; the online network is
evaluated on the same episodes too (the online_ columns; empty without ema_decay). The guarded_ columns:
the same policy behind the revisit guard (policies/revisit.py), as `reach-stack eval` and `deploy` run it
(`reach_stack.training.evaluation`: from the same rollouts wherever the guard revised nothing)."""
GOAL_POLICIES = ("greedy", "guarded")
"""Which evaluation `stop_at_success` judges: the plain greedy policy, or the same behind the revisit guard."""
AUX_DIM = 3
REPLAY_KEY = "replay_file"  # training-state metadata: the replay file saved with it (None: none)
AUX_SCALE_M = 0.1  # auxiliary targets in decimetres: offsets of up to ~1 m stay O(1) for the MSE


RUNTIME_KEY = "runtime"
"""config.json's section of how the run computes: "requested" (the run's `RuntimeConfig`, None fields chosen per
CPU; a resume keeps it but for the fields it is given), "chosen" (what this CPU got) and "updates" (the update
variant's record: why it was chosen, the trial's timings)."""
CONTINUOUS_TARGETS = ("random", "random-outside-region", "region")  # target modes 'auto' gives the fine set


def aux_target(info: dict[str, Any]) -> np.ndarray:
    """The auxiliary regression target of a frame: the target's offset from the tool [dm], (3,)."""
    return (np.asarray(info["target_m"]) - np.asarray(info["ee_position_m"])) / AUX_SCALE_M


@dataclass(frozen=True)
class TrainConfig:
    """One training run. `action_set` 'auto': 'fine' for random targets, else the paper's, with the `stop`
    action by which the policy declares arrival (episodes end on it: `reach_stack.env`). With
    `terminate_on_success` (`--oracle-stop`) the simulator oracle ends episodes instead and 'auto' adds no
    stop. Episode seeds come from the run seed's TRAIN stream, evaluations during training from its
    TRAIN_EVAL stream and the final report (`heldout_episodes`, after training stops) from HELDOUT
    (`reach_stack.seeds`): none shares a target with another.

    `randomise` names the domain randomisation of its training episodes (`reach_stack.randomisation`; both
    the training env and the evaluation env during training, the held-out report too): None, the default,
    becomes the preset's (`robust-v1` for the `robust-v1` preset, `none` for the others), so the run folder
    and checkpoints record it.

    `preset` holds a versioned preset name once constructed: an alias (`fast`) becomes its newest
    version (`fast-v2`), so the run folder and checkpoints record what the run trained with. Raises
    UnknownPresetError (a PolicyError) for an unknown name. A stored run config is read back with
    `stored_train_config`, which reads a bare name stored before names were versioned by its agent settings.
    """

    robot: str = "puma560"  # a catalogue name, or a user robot config's path (robots.user_robot.robot_spec)
    arch: str = "drl1"
    preset: str = "fast"
    targets: str = "random"
    action_set: str = "auto"
    reward: str = "distance"
    success_bonus: float = 0.0
    success_threshold_m: float = 0.02
    success_threshold_final_m: float | None = None  # set: a threshold curriculum from success_threshold_m to this
    terminate_on_success: bool = False  # the simulator oracle ends episodes (--oracle-stop); else the policy's stop
    stop_bonus: float = ReachConfig.stop_bonus
    false_stop_penalty: float = ReachConfig.false_stop_penalty
    joint_input: bool = False  # the policy also reads its joint angles (ReachConfig.joint_input)
    zoom: float | None = None  # a second view around the target, magnified this much (ReachConfig.zoom)
    rig: str = ReachConfig.rig  # how target and tool marker look (reach_stack.scene_objects.RIGS)
    steps: int = 30_000
    seed: int = 0
    link_scale: float = 1.0
    epoch_steps: int = 500
    eval_every_steps: int = 2_500
    eval_episodes: int = 20
    checkpoint_every_steps: int = 2_500
    stop_at_success: float | None = None
    goal_policy: str = "greedy"  # the evaluation stop_at_success judges (GOAL_POLICIES)
    save_replay: bool = True
    heldout_episodes: int = 100  # the final evaluation on the HELDOUT stream, after training (0: none)
    randomise: str | None = None  # a randomisation name (reach_stack.randomisation.RANDOMISATIONS); None: the preset's
    init_from: str | None = None  # start from this policy's weights ('pretrained' or a path): a fine-tune

    def __post_init__(self) -> None:
        object.__setattr__(self, "preset", resolve_preset_name(self.preset))
        if self.randomise is None:
            object.__setattr__(self, "randomise", preset_randomisation(self.preset))
        get_randomisation(self.randomise)  # an unknown name fails here, listing the valid ones
        for name in ("steps", "epoch_steps", "eval_every_steps", "eval_episodes", "checkpoint_every_steps"):
            if getattr(self, name) <= 0:
                raise ReachError(f"--{name.replace('_', '-')} must be a positive integer, "
                                 f"got {getattr(self, name)}")
        if self.heldout_episodes < 0:
            raise ReachError(f"--heldout-episodes must be >= 0, got {self.heldout_episodes}")
        if not 0 <= self.seed <= MAX_RUN_SEED:
            raise ReachError(f"--seed must be in 0..{MAX_RUN_SEED}, got {self.seed}")
        if not self.terminate_on_success and not make_action_set(self.resolved_action_set).has_stop:
            raise ReachError(f"action set {self.action_set!r} has no stop action, so nothing would end an episode "
                             f"before the step limit: use {with_stop(self.action_set)!r}, or --oracle-stop to "
                             "end episodes on the simulator's true distance")
        if not np.isfinite(self.link_scale) or self.link_scale <= 0:
            raise ReachError(f"link scale must be positive, got {self.link_scale}")
        if self.stop_at_success is not None and not 0 < self.stop_at_success <= 1:
            raise ReachError(f"stop_at_success is a success rate in (0, 1], got {self.stop_at_success}")
        if self.goal_policy not in GOAL_POLICIES:
            raise ReachError(f"goal_policy must be one of {', '.join(GOAL_POLICIES)}, got {self.goal_policy!r}")
        final = self.success_threshold_final_m
        if final is not None and not 0 < final <= self.success_threshold_m:
            raise ReachError(f"the curriculum's final success threshold must be in (0, {self.success_threshold_m}] m, "
                             f"got {final}")

    def next_threshold_m(self, current_m: float, epoch_success_rate: float) -> float:
        """The success threshold [m] after an epoch: tightened by CURRICULUM_FACTOR (not below the final
        one) when the epoch's training success rate reached CURRICULUM_PROMOTE, else unchanged."""
        return next_threshold_m(current_m, self.success_threshold_final_m, epoch_success_rate)

    @property
    def resolved_action_set(self) -> str:
        """The action set used: 'auto' picks 'fine' for continuous random targets (else 'paper'), with the
        stop action unless the oracle ends episodes."""
        if self.action_set != "auto":
            return self.action_set
        base = "fine" if self.targets in CONTINUOUS_TARGETS else "paper"
        return base if self.terminate_on_success else with_stop(base)

    def stream(self, purpose: Purpose) -> SeedStream:
        """The run's episode seeds for `purpose` (TRAIN, TRAIN_EVAL, HELDOUT)."""
        return SeedStream(purpose, self.seed)


def robot_description(config: TrainConfig) -> RobotDescription:
    """The (possibly link-scaled) robot of a run: a catalogue arm, or the user arm its config path names.

    A scaled arm's scene camera is framed from the scaled arm's own reach (hal.sim.scene.default_camera_pose),
    as the policies trained with `--link-scale` (and the sensitivity experiment's) saw it; the plants a policy
    is deployed on keep the nominal arm's camera instead (hal.open_arm.plant_description).
    Raises UnknownRobotError / RobotConfigError (robots.user_robot.resolve_robot) and HalError when the scene
    camera would not see the end effector at home, before anything is written.
    """
    desc = resolve_robot(config.robot)
    desc = desc if config.link_scale == 1.0 else scaled(desc, config.link_scale)
    check_camera_sees_home(desc)
    return desc


def reach_config(config: TrainConfig) -> ReachConfig:
    """The task settings of a run's envs."""
    return ReachConfig(action_set=config.resolved_action_set, reward=config.reward, targets=config.targets,
                       success_bonus=config.success_bonus, success_threshold_m=config.success_threshold_m,
                       terminate_on_success=config.terminate_on_success, stop_bonus=config.stop_bonus,
                       false_stop_penalty=config.false_stop_penalty, joint_input=config.joint_input,
                       zoom=config.zoom, rig=config.rig, randomisation=get_randomisation(str(config.randomise)))


def resolve_agent_config(config: TrainConfig, overrides: Mapping[str, Any] | None = None) -> AgentConfig:
    """The run's agent settings: its preset with its network and `overrides` (AgentConfig fields) applied; a
    fine-tune (`init_from`) explores from FINE_TUNE_EPSILON_START unless `overrides` set `epsilon_start`.

    Raises PolicyError for an unknown preset, ReachError for a `network` override (the run's `arch` names
    it), or TypeError for an override AgentConfig lacks.
    """
    overrides = dict(overrides or {})
    if "network" in overrides:
        raise ReachError(f"choose the network with --arch (TrainConfig.arch), not --set network={overrides['network']}")
    if config.init_from is not None:
        overrides.setdefault("epsilon_start", FINE_TUNE_EPSILON_START)
    return dataclasses.replace(get_preset(config.preset), network=config.arch, **overrides)


def stored_train_config(train: Mapping[str, Any], agent: Mapping[str, Any], **changes: Any) -> TrainConfig:
    """The TrainConfig of a stored run config (its "train" and "agent" sections) with `changes` applied: a
    bare preset name stored before names were versioned is read as the version of that time that the
    stored agent settings match (`policies.presets.stored_preset_name`), never as today's newest."""
    # a run stored before declared stops ended episodes on the oracle, and had no held-out evaluation
    fields = {"terminate_on_success": True, "heldout_episodes": 0, **train, **changes}
    if "preset" in fields:
        fields["preset"] = stored_preset_name(fields["preset"], agent)
    return TrainConfig(**fields)


def resume_agent_config(stored: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> AgentConfig:
    """A resumed run's agent settings: the stored ones; `overrides` that differ from them are ignored with a
    logging WARNING naming them (they would change what is learned; how it computes is the RuntimeConfig's)."""
    overrides = dict(overrides or {})
    ignored = {k: v for k, v in overrides.items() if stored.get(k) != v}
    if ignored:
        log.warning("--resume keeps the run's agent settings; ignoring %s (stored: %s)", ignored,
                    {k: stored.get(k) for k in ignored})
    return AgentConfig(**stored)


def stored_run_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """A stored config.json with the runtime fields an older one keeps in its "agent" section
    (`policies.runtime.split_agent_fields`) moved to its "runtime" section's "requested".

    Raises ConfigError for a runtime field of a bad value.
    """
    if not isinstance(config.get("agent"), Mapping):
        return dict(config)
    agent, legacy = split_agent_fields(config["agent"])
    runtime = dict(config[RUNTIME_KEY]) if isinstance(config.get(RUNTIME_KEY), Mapping) else {}
    runtime.setdefault("requested", legacy.to_dict())
    return {**config, "agent": agent, RUNTIME_KEY: runtime}


def stored_runtime(config: Mapping[str, Any]) -> RuntimeConfig:
    """The RuntimeConfig a `stored_run_config` requested (all None: chosen per CPU). Raises ConfigError."""
    section = config.get(RUNTIME_KEY)
    requested = section.get("requested") if isinstance(section, Mapping) else None
    return RuntimeConfig.from_dict(requested) if isinstance(requested, Mapping) else RuntimeConfig()


def make_env(config: TrainConfig, description: RobotDescription | None = None) -> ReachEnv:
    """A sim env (kinematic fast path) configured for the run."""
    desc = description or robot_description(config)
    return ReachEnv(arm=open_arm(desc, ArmSpec(backend="sim", motion="direct")), config=reach_config(config))


@dataclass
class TrainResult:
    """What a run achieved; times in seconds (train_wall_s excludes evaluation)."""

    run_dir: Path
    env_steps: int
    wall_s: float
    train_wall_s: float
    last_eval: dict[str, Any]
    best_success: float
    reached_goal_at_step: int | None
    interrupted: bool = False
    heldout: dict[str, Any] = dataclasses.field(default_factory=dict)  # the final held-out evaluation


class Trainer:
    """Trains one DQN agent in one sim env and keeps its run folder up to date.

    `agent_overrides`: AgentConfig fields over the preset's (a resume keeps the stored ones).
    `runtime`: how updates compute (None fields chosen for this CPU); a resume keeps the stored run's
    but for the fields `runtime` sets.
    `progress`: a live progress bar on stderr when it is a terminal (never in a log file).
    """

    def __init__(self, config: TrainConfig, out: str | Path, resume: bool = False,
                 agent_overrides: dict[str, Any] | None = None, runtime: RuntimeConfig | None = None,
                 progress: bool = True) -> None:
        # exploration pushes against the joint limits all the time: clamps are expected here; close() restores
        self._hal_log = logging.getLogger("hal.arm")
        self._hal_log_level = self._hal_log.level
        self._hal_log.setLevel(logging.ERROR)
        runtime = runtime or RuntimeConfig()
        if not resume:  # a bad setting is refused before the run folder exists
            agent_config = resolve_agent_config(config, agent_overrides)
            robot_description(config)
        if resume:
            self.run = RunFolder.create(out, resume)
            # refused before any write
            stored = self.run.read_config({"train": TrainConfig, "agent": AgentConfig}, upgrade=stored_run_config)
            stored_config = stored_train_config(stored["train"], stored["agent"])
            _warn_ignored_on_resume(config, asdict(stored_config))
            config = dataclasses.replace(stored_config, steps=config.steps)
            agent_config = resume_agent_config(stored["agent"], agent_overrides)
            runtime = stored_runtime(stored).updated(runtime)
        self.config, self.agent_config, self.runtime, self.progress = config, agent_config, runtime, progress
        self.description = robot_description(config)
        self.env = make_env(config, self.description)
        self.eval_env = make_env(config, self.description)
        # int(): gymnasium gives a numpy int, which torch.load(weights_only=True) refuses in the training state
        self.agent = DQNAgent(agent_config, int(self.env.action_space.n), seed=config.seed,
                              aux_dim=AUX_DIM if agent_config.aux_weight > 0 else 0,
                              observation=self.env.observation_spec,
                              stop_action=self.env.action_set.stop_index, runtime=runtime)
        self.best = BestBar()
        self.curriculum = ThresholdCurriculum(config.success_threshold_m, config.success_threshold_final_m)
        self._train_seeds = config.stream(Purpose.TRAIN)
        self.wall_offset_s = 0.0
        self.train_wall_offset_s = 0.0
        self._state_replay: str | None = None  # the replay file the training state on disk names
        self._saved_at: int | None = None  # the env step this trainer last saved at (None: not yet)
        self._init_record: dict[str, Any] | None = None  # the policy a fine-tune started from (WarmStart.record)
        if not resume:
            try:
                self._start_new(out)
            except BaseException:
                self.close()
                raise
        self.metrics = CsvLog(self.run.path / "metrics.csv", EPOCH_FIELDS)
        self.evals = CsvLog(self.run.path / "eval.csv", EVAL_FIELDS)
        if resume:
            self._restore()
            self._store_new_total(stored)
            self.run.write_config({**stored_run_config(self.run.read_config()), RUNTIME_KEY: self.runtime_record()})
        else:
            self.run.write_config({"train": asdict(config), "agent": agent_config.to_dict(),
                                   "env": asdict(self.env.config),
                                   "metadata": self._metadata().to_dict(), RUNTIME_KEY: self.runtime_record()})
        self._tb = _tensorboard_writer(self.run.path)

    # ------------------------------------------------------------------ state
    @property
    def threshold_m(self) -> float:
        """The curriculum's current success threshold [m]."""
        return self.curriculum.threshold_m

    @property
    def best_success(self) -> float:
        """The success rate best.pt was saved with (-1: none at the current threshold yet)."""
        return self.best.success

    def runtime_record(self) -> dict[str, Any]:
        """How this start of the run computes (config.json's "runtime", RUNTIME_KEY): the RuntimeConfig asked
        for, what was chosen for this CPU and why. It changes results only by float rounding; a resume on
        another CPU chooses anew."""
        variant = self.agent.tuning.variant
        chosen = RuntimeConfig.of(threads=variant.threads, bf16=variant.bf16, channels_last=variant.channels_last)
        return {"requested": self.runtime.to_dict(), "chosen": chosen.to_dict(), "updates": self.agent.tuning.to_dict()}

    def _metadata(self) -> CheckpointMetadata:
        return CheckpointMetadata(
            robot=self.description.name, action_set=self.env.config.action_set,
            n_actions=int(self.env.action_space.n), network=self.agent_config.network,
            preset=self.config.preset, link_scale=self.config.link_scale, env_steps=self.agent.env_steps,
            observation=self.env.observation_spec,
            extra={"targets": self.config.targets, "reward": self.config.reward, "seed": self.config.seed,
                   "seed_stream": self.config.stream(Purpose.TRAIN).describe(), "episodes": self.agent.episodes,
                   "oracle_stop": self.config.terminate_on_success, "rig": self.config.rig,
                   "best_success": self.best_success, "success_threshold_m": self.threshold_m,
                   "ema_decay": self.agent_config.ema_decay,
                   "randomisation": randomisation_record(str(self.config.randomise), self.env.config.randomisation),
                   "init_from": self._init_record, "wall_s": self.wall_offset_s,
                   "train_wall_s": self.train_wall_offset_s},
        )

    def _start_new(self, out: str | Path) -> None:
        """Load the weights a fine-tune starts from (refused before the run folder exists when they do not fit),
        then create the run folder. Raises ReachError / PolicyError."""
        if self.config.init_from is not None:
            start = warm_start(self.config.init_from, self._metadata())
            self.agent.load_weights(start.weights)
            self._init_record = start.record()
        self.run = RunFolder.create(out, resume=False)

    def _restore(self) -> None:
        if not self.run.training_state.is_file():
            log.warning("no training state in %s yet: starting from step 0", self.run.path)
            # rows logged before a crash that came before the first save would precede the new ones
            self.metrics.truncate_after(0)
            self.evals.truncate_after(0)
            return
        replay = self._saved_replay()
        self._state_replay = None if replay is None else replay.name
        if replay is not None:
            self.agent.replay = load_replay(replay)
        meta = load_training_state(self.run.training_state, self.agent,
                                   expect={"robot": self.description.name, "network": self.agent_config.network})
        if replay is None:  # the buffer refills from empty before updates resume
            self.agent.forget_owed_updates()
        self._set_threshold(float(meta.extra.get("success_threshold_m", self.config.success_threshold_m)))
        newer_bar, kept_above_m = self._newer_best()
        self.best = BestBar(max(float(meta.extra.get("best_success", -1.0)), newer_bar), kept_above_m)
        self._init_record = meta.extra.get("init_from")
        self.wall_offset_s = float(meta.extra.get("wall_s", 0.0))
        self.train_wall_offset_s = float(meta.extra.get("train_wall_s", 0.0))
        self.metrics.truncate_after(self.agent.env_steps)
        self.evals.truncate_after(self.agent.env_steps)
        # transitions of the episode cut by the interruption must not be stitched to the new one
        self.agent.replay.end_episode(0)

    def _newer_best(self) -> tuple[float, float]:
        """What a best.pt written after the state being resumed (an evaluation between the last save and a
        SIGKILL) asks of its successor: (the success to beat, the curriculum threshold [m] the run must be
        at to replace it). So the resumed run replaces it only with a better policy, never with a worse one
        judged "best" against the older state's bar; one judged at a tighter threshold than the state's is
        kept until the run tightens to it (which resets the bar, as any tightening does). (-1, inf) when
        there is no such file."""
        try:
            meta = load_checkpoint(self.run.best_checkpoint).metadata
        except PolicyError:  # none yet, or unreadable: nothing to keep
            return -1.0, math.inf
        if meta.env_steps <= self.agent.env_steps:
            return -1.0, math.inf
        judged_at = float(meta.extra.get("success_threshold_m", self.threshold_m))
        return (float(meta.extra.get("best_success", -1.0)) if judged_at == self.threshold_m else -1.0), judged_at

    def _store_new_total(self, stored: dict[str, Any]) -> None:
        """After a successful restore: a changed --steps total is stored for later resumes. Raises ReachError
        for a total below the steps already done."""
        done = self.agent.env_steps
        if self.config.steps < done:
            raise ReachError(f"the run in {self.run.path} has {done} env steps already: --steps must be at least "
                             f"{done} (its stored total is {stored['train'].get('steps')})")
        if stored["train"].get("steps") != self.config.steps:
            self.run.write_config({**stored, "train": {**stored["train"], "steps": self.config.steps}})

    def _saved_replay(self) -> Path | None:
        """The replay file saved with the training state (None: saved without one, or it is gone)."""
        extra = read_training_metadata(self.run.training_state).extra
        name = extra.get(REPLAY_KEY, LEGACY_REPLAY)  # a state without the key predates replay names
        path = None if name is None else self.run.replay_file(name)
        if path is not None and not path.is_file():
            if name != LEGACY_REPLAY:
                log.warning("the replay file %s saved with the training state is missing: resuming with an "
                            "empty buffer", path)
            return None
        return path

    def save(self, wall_s: float, train_wall_s: float) -> None:
        """Write the replay (optionally), the training state naming it, and the latest policy, each atomically.

        The replay file is named for its step and written first; older ones are removed only once the
        new state is on disk, so a kill at any moment leaves a state and the replay saved with it.
        """
        self.wall_offset_s, self.train_wall_offset_s = wall_s, train_wall_s
        meta = self._metadata()
        replay = None
        if self.config.save_replay:
            replay = save_replay(self.run.replay_file(replay_name(self.agent.env_steps)), self.agent.replay)
        named = {**meta.extra, REPLAY_KEY: None if replay is None else replay.name}
        try:
            save_training_state(self.run.training_state, self.agent, dataclasses.replace(meta, extra=named))
        except BaseException:
            if replay is not None and replay.name != self._state_replay:  # no state names it: don't keep it
                replay.unlink(missing_ok=True)
            raise
        self._state_replay = named[REPLAY_KEY]
        save_checkpoint(self.run.latest_checkpoint, self.agent.policy_net.state_dict(), meta)
        self._saved_at = self.agent.env_steps
        for stale in self.run.replay_files():
            if stale != replay:
                stale.unlink(missing_ok=True)

    # ------------------------------------------------------------------ loop
    def run_training(self) -> TrainResult:
        """Train until `steps` env steps (or the success goal); returns what was achieved.

        Every env step: act, step the env, store the transition and update when one is due (`_step`). Every
        `epoch_steps`: log the epoch (the curriculum may tighten the threshold). Every `eval_every_steps` and
        at the last step: evaluate (stopping at the goal). Every `checkpoint_every_steps`: save.
        """
        cfg, agent = self.config, self.agent
        clock = RunClock(self.wall_offset_s, self.train_wall_offset_s)  # save() updates the offsets as it goes
        frame = self._start_episode()
        epoch = _EpochStats()
        last_eval: dict[str, Any] = self._goal_met_when_saved()
        reached_at: int | None = agent.env_steps if last_eval else None
        interrupted = False
        restore_sigterm = _sigterm_interrupts()
        # disable=None: tqdm shows the bar on a terminal only, so a log file keeps the evaluation lines readable
        bar = tqdm(total=cfg.steps, initial=agent.env_steps, disable=None if self.progress else True, unit="step",
                   dynamic_ncols=True, desc=f"train {self.description.name}/{cfg.targets}")
        try:
            while reached_at is None and agent.env_steps < cfg.steps:
                frame = self._step(frame, epoch)
                bar.update(1)
                step = agent.env_steps
                if step % cfg.epoch_steps == 0:
                    self._log_epoch(epoch, clock, bar)
                    epoch = _EpochStats()
                if step % cfg.eval_every_steps == 0 or step == cfg.steps:
                    last_eval = self._evaluate(clock, bar)
                    if self._meets_goal(last_eval):
                        reached_at = step
                        break
                if step % cfg.checkpoint_every_steps == 0:
                    self.save(clock.wall_s(), clock.train_wall_s())
        except KeyboardInterrupt:
            interrupted = True
            bar.write("interrupted: saving the run so that --resume continues it ...")
        except NonFiniteError as exc:
            bar.close()
            kept = (f"the last good checkpoint is {self.run.latest_checkpoint}"
                    if self.run.latest_checkpoint.is_file() else "no checkpoint had been saved yet")
            raise ReachError(f"{exc}. Stopped at env step {agent.env_steps}; {kept}") from exc
        finally:
            bar.close()
            restore_sigterm()
        return self._finish(clock, last_eval, reached_at, interrupted)

    def _start_episode(self) -> _Frame:
        """Reset the training env for the next episode of the TRAIN stream: its first frame."""
        obs, info = self.env.reset(seed=self._train_seeds.seed(self.agent.episodes))
        return self._frame(obs, info)

    def _frame(self, gym_obs: Any, info: dict[str, Any]) -> _Frame:
        """What the agent stores of one env state: the typed observation, the auxiliary target (None without
        the auxiliary loss) and the stop action's reward there (None without a stop action)."""
        return _Frame(Observation.from_gym(gym_obs), aux_target(info) if self.agent.aux_dim > 0 else None,
                      None if self.agent.stop_action is None else self.env.stop_reward(info))

    def _step(self, now: _Frame, epoch: _EpochStats) -> _Frame:
        """One env step from `now`: act (epsilon-greedy), step, store the transition (the agent updates when
        one is due). Returns the next frame: a new episode's first after an episode's end."""
        action = self.agent.act(now.obs, self.agent.env_steps)
        gym_next, reward, terminated, truncated, info = self.env.step(action)
        after = self._frame(gym_next, info)
        stats = self.agent.observe(now.obs, action, reward, after.obs, terminated, truncated, aux_obs=now.aux,
                                   aux_next=after.aux, stop_obs=now.stop, stop_next=after.stop)
        epoch.add(reward, stats)
        if terminated or truncated:
            epoch.end_episode(info)
            return self._start_episode()
        return after

    def _log_epoch(self, epoch: _EpochStats, clock: RunClock, bar: tqdm) -> None:
        """Write the epoch's metrics.csv row; tighten the threshold when the curriculum says so."""
        cfg, step = self.config, self.agent.env_steps
        row = epoch.row(step, cfg.epoch_steps, self.agent.epsilon(step), self.agent.updates, clock.wall_s(),
                        clock.epoch_steps_per_s(len(epoch.rewards)))
        self.metrics.append(row)
        tightened = self.curriculum.after_epoch(row["success_rate"], full_epoch=len(epoch.rewards) == cfg.epoch_steps)
        if tightened is not None:
            self._set_threshold(tightened)
            self.best.tightened()
            bar.write(f"step {step}: success threshold tightened to {100 * tightened:.2f} cm")
        self._tb_scalars(row, step)
        bar.set_postfix(reward=f"{row['avg_episode_return']:.2f}", success=f"{row['success_rate']:.0%}",
                        eps=f"{row['epsilon']:.2f}")

    def _evaluate(self, clock: RunClock, bar: tqdm) -> dict[str, Any]:
        """One evaluation on the TRAIN_EVAL stream (`training.evaluation.evaluate_during_training`): its
        eval.csv row, best.pt when it clears the bar; returns its summary (what the goal is judged on)."""
        step, wall_s, train_wall_s = self.agent.env_steps, clock.wall_s(), clock.train_wall_s()
        online = self.agent.policy(self.agent.online) if self.agent.ema is not None else None
        with clock.evaluating():
            figures = evaluate_during_training(self.policy(), online, self.eval_env, self.config.eval_episodes,
                                               self.config.stream(Purpose.TRAIN_EVAL), self.threshold_m)
            summary = figures.summary
            self.evals.append({"step": step, "wall_s": round(wall_s, 2), "train_wall_s": round(train_wall_s, 2),
                               **summary, **figures.online})
            if self._beats_best(summary[self._goal_key]):
                self.best.success = summary[self._goal_key]
                save_checkpoint(self.run.best_checkpoint, self.agent.policy_net.state_dict(), self._metadata())
        bar.write(f"step {step}: eval success {summary['success_rate']:.0%}, final distance "
                  f"{summary['final_distance_cm_mean']:.1f} cm (median {summary['final_distance_cm_median']:.1f}); "
                  f"behind the revisit guard {summary['guarded_success_rate']:.0%} ({figures.rollouts} episodes run)")
        return summary

    def _finish(self, clock: RunClock, last_eval: dict[str, Any], reached_at: int | None,
                interrupted: bool) -> TrainResult:
        """After the loop: save (unless the loop's checkpoint at this step already saved this state: the last
        step of a run whose total is a multiple of checkpoint_every_steps), plot the reward curve, the held-out
        report (not after an interruption), and eval_summary.json."""
        cfg, agent = self.config, self.agent
        wall, train_wall = clock.wall_s(), clock.train_wall_s()
        if self._saved_at != agent.env_steps:  # a second save would rewrite the same replay, state and policy
            self.save(wall, train_wall)
        plot_reward_curve(self.metrics.rows(), self.evals.rows(), self.run.path / "reward_curve.png",
                          title=f"{self.description.name} / {cfg.arch} / {cfg.preset} / {cfg.targets} targets")
        heldout = self._heldout_eval() if not interrupted else {}
        if last_eval or heldout:
            self.run.write_json("eval_summary.json", {**last_eval, "env_steps": agent.env_steps,
                                                      "wall_s": round(wall, 2),
                                                      "train_wall_s": round(train_wall, 2),
                                                      **({"heldout": heldout} if heldout else {})})
        if self._tb is not None:
            self._tb.close()
        return TrainResult(self.run.path, agent.env_steps, wall, train_wall, last_eval,
                           self.best_success, reached_at, interrupted, heldout)

    def _meets_goal(self, summary: Mapping[str, Any]) -> bool:
        """Whether an evaluation's success rate (of `goal_policy`) meets `stop_at_success` (a curriculum
        stops at its end only)."""
        goal = self.config.stop_at_success
        success = summary.get(self._goal_key)
        return goal is not None and self.curriculum.at_final and success is not None and success >= goal

    @property
    def _goal_key(self) -> str:
        """The evaluation column `goal_policy` names: what the goal and best.pt are judged on."""
        return "guarded_success_rate" if self.config.goal_policy == "guarded" else "success_rate"

    def _goal_met_when_saved(self) -> dict[str, Any]:
        """The restored run's last evaluation when it was made at the saved step and met the goal, else {}.

        A run saved right after it stopped at its goal, and resumed before its caller had the result,
        trains no further. Evaluations after the saved step were dropped on restore.
        """
        if self.config.stop_at_success is None:
            return {}
        rows = self.evals.rows()
        if not rows or int(float(rows[-1]["step"])) != self.agent.env_steps or not rows[-1]["success_rate"]:
            return {}
        last = rows[-1]
        summary: dict[str, Any] = {key: float(value) if value else None for key, value in last.items()
                                   if key not in ("step", "wall_s", "train_wall_s")}
        summary["episodes"] = self.config.eval_episodes
        return summary if self._meets_goal(summary) else {}

    def _beats_best(self, success: float) -> bool:
        """Whether an evaluation with this success rate replaces best.pt (`training.best.BestBar`)."""
        return self.best.beats(success, self.threshold_m)

    def _heldout_eval(self) -> dict[str, Any]:
        """The run's report: the final policy, greedy and behind the revisit guard, on `heldout_episodes`
        episodes of the HELDOUT stream, which nothing during training saw or was judged on ({} for 0)."""
        episodes = self.config.heldout_episodes
        if episodes == 0:
            return {}
        t0 = time.perf_counter()
        both = greedy_and_guarded(self.policy(), self.eval_env, episodes, self.config.stream(Purpose.HELDOUT))
        return {"greedy": both.greedy.summary(), "guarded": both.guarded.summary(),
                "eval_wall_s": round(time.perf_counter() - t0, 2),
                "success_threshold_cm": round(100 * self.threshold_m, 3)}

    def _set_threshold(self, threshold_m: float) -> None:
        """Use `threshold_m` [m] as the success threshold of the curriculum and both envs."""
        self.curriculum.threshold_m = threshold_m
        for env in (self.env, self.eval_env):
            env.set_success_threshold(threshold_m)

    def policy(self) -> QNetworkPolicy:
        """The current policy, greedy (the weight average with ema_decay, else the online network)."""
        return self.agent.policy()

    def _tb_scalars(self, row: dict[str, Any], step: int) -> None:
        if self._tb is None:
            return
        for key in ("avg_episode_return", "success_rate", "final_distance_cm", "loss", "epsilon"):
            value = row.get(key)
            if isinstance(value, float) and np.isfinite(value):
                self._tb.add_scalar(f"train/{key}", value, step)

    def close(self) -> None:
        """Release both envs and give the HAL its clamp warnings back."""
        self.env.close()
        self.eval_env.close()
        self._hal_log.setLevel(self._hal_log_level)


@dataclass(frozen=True)
class _Frame:
    """What the agent stores of one env state (`Trainer._frame`)."""

    obs: Observation
    aux: np.ndarray | None
    stop: float | None


class _EpochStats:
    """Accumulates one epoch of training episodes."""

    def __init__(self) -> None:
        self.rewards: list[float] = []
        self.returns: list[float] = []
        self.successes: list[bool] = []
        self.finals: list[float] = []
        self.losses: list[float] = []
        self.aux_losses: list[float] = []
        self.q_means: list[float] = []
        self._episode_return = 0.0

    def add(self, reward: float, stats: list[dict[str, float]]) -> None:
        self.rewards.append(reward)
        self._episode_return += reward
        for s in stats:
            self.losses.append(s["loss"])
            if "aux_loss" in s:
                self.aux_losses.append(s["aux_loss"])
            self.q_means.append(s["q_mean"])

    def end_episode(self, info: dict[str, Any]) -> None:
        self.returns.append(self._episode_return)
        self._episode_return = 0.0
        self.successes.append(bool(info["success"]))
        self.finals.append(float(info["distance_m"]))

    def row(self, step: int, epoch_steps: int, epsilon: float, updates: int, wall_s: float,
            steps_per_s: float) -> dict[str, Any]:
        """The epoch's metrics.csv row (`steps_per_s`: the run clock's, `RunClock.epoch_steps_per_s`)."""
        return {
            "step": step, "epoch": step // epoch_steps, "episodes": len(self.returns),
            "avg_reward_per_step": float(np.mean(self.rewards)) if self.rewards else float("nan"),
            "avg_episode_return": float(np.mean(self.returns)) if self.returns else float("nan"),
            "success_rate": float(np.mean(self.successes)) if self.successes else float("nan"),
            "final_distance_cm": 100 * float(np.mean(self.finals)) if self.finals else float("nan"),
            "epsilon": float(epsilon), "loss": float(np.mean(self.losses)) if self.losses else float("nan"),
            "q_mean": float(np.mean(self.q_means)) if self.q_means else float("nan"),
            "aux_loss": float(np.mean(self.aux_losses)) if self.aux_losses else float("nan"),
            "updates": updates, "wall_s": round(wall_s, 2),
            "steps_per_s": steps_per_s,
        }


def stored_steps(out: str | Path) -> int | None:
    """The total env steps stored in the run folder `out` (None: no readable run config there)."""
    try:
        return int(RunFolder(Path(out)).read_config()["train"]["steps"])
    except (OSError, KeyError, TypeError, ValueError):  # ValueError: not JSON
        return None


def _warn_ignored_on_resume(given: TrainConfig, stored: dict[str, Any]) -> None:
    """A resumed run keeps its stored config: say which explicitly given settings are ignored."""
    defaults = asdict(TrainConfig())
    # a field the stored config lacks (a run of an older version) was at its default
    kept = {**defaults, **stored}
    ignored = {k: v for k, v in asdict(given).items() if k != "steps" and v != kept[k] and v != defaults[k]}
    if ignored:
        log.warning("--resume keeps the run's stored config; ignoring %s (stored: %s)", ignored,
                    {k: kept[k] for k in ignored})


def _sigterm_interrupts() -> Callable[[], None]:
    """Treat SIGTERM (a scheduler or `kill`) like Ctrl-C: the run saves, then exits. Returns the undo."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    return lambda: signal.signal(signal.SIGTERM, previous)


def _tensorboard_writer(run_dir: Path):
    """A SummaryWriter when tensorboard is installed, else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


__all__ = ["CURRICULUM_FACTOR", "CURRICULUM_PROMOTE", "TrainConfig", "Trainer", "TrainResult", "make_env",
           "EvalResult"]
