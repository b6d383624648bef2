"""`AgentConfig` (every DQN hyper-parameter, with units) and the preset registry.

Presets are immutable and versioned: `FAMILY-vN` names one set of values for good (a registered
version is never replaced), and the bare family name (`fast`, `paper`) is an alias of its newest
version. A run records the versioned name (`reach_stack.train.TrainConfig` resolves an alias), so a
later version never changes what an earlier run means.

- `paper-v1` (alias `paper`): as the paper describes it: epsilon fixed at 0.1, gamma 0.95, the network
  updated after each (75-step) episode, plain DQN targets. What the paper does not say is taken from the
  DQN it builds on (Mnih et al. 2015, its ref. [4]) where that fits a short run, and documented on the
  field: batch 32, replay 100k frames, one gradient step per 4 env steps (deferred to the episode's
  end here: ~19 per 75-step episode), Huber loss; Adam at lr 2.5e-4 (Mnih's RMSProp rate; Caffe's
  solver is not stated); target sync every 1000 updates (Mnih: 10k, too slow for short runs);
  learning starts after 1000 env steps.
- `fast-v1`: a starting point for wall-clock learning speed on 2 CPU cores: Double DQN, 3-step
  returns, gamma 0.9, epsilon 1.0 -> 0.05 over 10k env steps, updates every 4 env steps, target sync
  every 250 updates (= 1000 env steps), DrQ shifts of +-4 px; no auxiliary loss, no weight average.
  The paper's experiments (`reach_stack.experiments`) ran with it.
- `fast-v2` (alias `fast`, the default): `fast-v1` plus the auxiliary offset loss (aux_weight 1.0) and a
  policy that is a running average of the online weights (ema_decay 0.9998; exploration uses the online
  net). Tuned on the real env (docs/tuning.md). The auxiliary loss needs a per-frame target vector: a
  DQNAgent built from it needs `aux_dim` (the trainer gives the target's offset from the tool,
  `reach_stack.train.AUX_DIM` = 3 values), or `aux_weight=0` when there is none.
- `robust-v1` (alias `robust`): the agent settings of `fast-v2`, for runs that train under domain
  randomisation. A preset holds agent settings only; which randomisation a run of a preset version trains
  with is the application's (`reach_stack.randomisation.PRESET_RANDOMISATION`: the `robust-v1` randomisation
  of link lengths, camera pose, light, colours, target size and joint readings).

A run folder written before names were versioned stores a bare `fast` or `paper`:
`stored_preset_name` reads it as the version of that time whose values its stored agent settings match.

Override single fields with `dataclasses.replace(get_preset("fast"), lr=1e-4)`.

How updates compute (torch threads, precision, memory format) is not part of a preset nor of AgentConfig:
it changes results only by float rounding, and sits in `policies.runtime.RuntimeConfig`, passed to the agent
beside its AgentConfig.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

from policies.errors import ConfigError, UnknownPresetError
from policies.networks import list_networks

UpdateMode = Literal["steps", "episode"]
UPDATE_MODES: tuple[str, ...] = ("steps", "episode")


@dataclass(frozen=True)
class AgentConfig:
    """All DQN hyper-parameters. Counts are env steps unless the name says updates.

    Raises ConfigError (naming the field and its valid range) from the constructor.
    """

    network: str = "drl1"  # a name from policies.networks.list_networks()
    gamma: float = 0.95  # discount per env step, in (0, 1]
    n_step: int = 3  # steps summed in the return before bootstrapping (1 = plain DQN)
    double_dqn: bool = True  # online net picks the next action, target net values it
    lr: float = 2.5e-4  # Adam learning rate
    adam_eps: float = 1e-8  # Adam epsilon
    batch_size: int = 32  # transitions per gradient step
    replay_capacity: int = 100_000  # frame slots (~ transitions; one frame of 7 kB each)
    learning_starts: int = 1000  # transitions in the replay buffer before the first update
    train_freq: int = 4  # env steps per `gradient_steps` updates
    gradient_steps: int = 1  # updates per `train_freq` env steps
    update_mode: UpdateMode = "steps"  # "steps": update as steps accrue; "episode": at each episode end
    target_update_interval: int = 250  # updates between hard target syncs (tau = 1)
    tau: float = 1.0  # 1: hard copy every interval; < 1: Polyak average after every update
    max_grad_norm: float = 10.0  # global L2 gradient-norm clip
    huber_delta: float = 1.0  # smooth_l1 beta: quadratic below, linear above (in Q units)
    epsilon_start: float = 1.0  # exploration probability at env step 0
    epsilon_end: float = 0.05  # exploration probability after the decay
    epsilon_decay_steps: int = 10_000  # env steps of the linear decay (0: always epsilon_end)
    augment_shift_px: int = 0  # DrQ-style random shift of sampled observations by up to this many pixels
    aux_weight: float = 0.0  # weight of the auxiliary MSE on the features (0: off); target: tool-to-target offset
    ema_decay: float = 0.0  # the policy is a Polyak average of the online weights: decay per update after a
    # warm-up (0: off; 0.9998 averages over at most ~5000 updates = 20k env steps at train_freq 4)
    stop_upweight: float = 20.0  # agents with a stop action: extra weight of the stop-value loss on samples whose
    # stop value is above the batch's lowest (near the target; ~1-3 % of frames, else the mean swamps them)

    def __post_init__(self) -> None:
        _check(self.network in list_networks(), "network", self.network,
               f"one of {', '.join(list_networks())}")
        _check(0.0 < self.gamma <= 1.0, "gamma", self.gamma, "in (0, 1]")
        _check(self.lr > 0.0 and self.adam_eps > 0.0, "lr/adam_eps", (self.lr, self.adam_eps), "> 0")
        for name in ("n_step", "batch_size", "train_freq", "gradient_steps", "target_update_interval"):
            _check(getattr(self, name) >= 1, name, getattr(self, name), ">= 1")
        _check(self.learning_starts >= 0, "learning_starts", self.learning_starts, ">= 0")
        _check(self.replay_capacity > max(self.learning_starts, self.batch_size) + self.n_step + 4,
               "replay_capacity", self.replay_capacity, "larger than learning_starts and batch_size")
        _check(self.update_mode in UPDATE_MODES, "update_mode", self.update_mode, f"one of {UPDATE_MODES}")
        _check(0.0 < self.tau <= 1.0, "tau", self.tau, "in (0, 1]")
        _check(self.max_grad_norm > 0.0 and self.huber_delta > 0.0, "max_grad_norm/huber_delta",
               (self.max_grad_norm, self.huber_delta), "> 0")
        for name in ("epsilon_start", "epsilon_end"):
            _check(0.0 <= getattr(self, name) <= 1.0, name, getattr(self, name), "in [0, 1]")
        _check(0 <= self.augment_shift_px <= 16, "augment_shift_px", self.augment_shift_px, "in 0..16")
        _check(self.aux_weight >= 0.0, "aux_weight", self.aux_weight, ">= 0")
        _check(0.0 <= self.ema_decay < 1.0, "ema_decay", self.ema_decay, "in [0, 1)")
        _check(0.0 <= self.stop_upweight <= 1000.0, "stop_upweight", self.stop_upweight, "in [0, 1000]")
        _check(self.epsilon_decay_steps >= 0, "epsilon_decay_steps", self.epsilon_decay_steps, ">= 0")

    def to_dict(self) -> dict[str, Any]:
        """Plain-python form (for run folders and checkpoint metadata)."""
        return asdict(self)


def _check(ok: bool, name: str, value: object, valid: str) -> None:
    if not ok:
        raise ConfigError(f"AgentConfig.{name} = {value!r} is invalid; it must be {valid}")


_VERSIONED = re.compile(r"^(?P<family>[a-z][a-z0-9]*(?:-[a-z0-9]+)*?)-v(?P<version>[1-9][0-9]*)$")
_PRESETS: dict[str, AgentConfig] = {}  # versioned name -> its values, never replaced
_NEWEST: dict[str, str] = {}  # family (the alias) -> its newest versioned name
DEFAULT_PRESET = "fast"  # an alias: new runs get the newest fast version


def register_preset(name: str, config: AgentConfig) -> None:
    """Add the preset version `name` (`FAMILY-vN`); the alias FAMILY then names its newest version.

    Raises ConfigError for a name already registered (a version is immutable: register FAMILY-v(N+1))
    or a name that is not `FAMILY-vN`.
    """
    match = _VERSIONED.match(name)
    if match is None:
        raise ConfigError(f"preset name {name!r} is not versioned: name it FAMILY-vN (e.g. {name}-v1); "
                          f"the bare FAMILY is the alias of its newest version")
    if name in _PRESETS:
        raise ConfigError(f"preset {name!r} is already registered and a version never changes: register "
                          f"the new values as the next version of {match['family']!r}")
    if match["family"] in _PRESETS:
        raise ConfigError(f"preset family {match['family']!r} would alias a registered version's name")
    _PRESETS[name] = config
    newest = _NEWEST.get(match["family"])
    if newest is None or _version(newest) < int(match["version"]):
        _NEWEST[match["family"]] = name


def _version(name: str) -> int:
    match = _VERSIONED.match(name)
    return int(match["version"]) if match else 0


def list_presets() -> list[str]:
    """Every name a preset is found by, sorted: the versions and the aliases."""
    return sorted([*_PRESETS, *_NEWEST])


def preset_aliases() -> dict[str, str]:
    """Each alias (a preset family) and the newest version it names."""
    return dict(sorted(_NEWEST.items()))


def resolve_preset_name(name: str) -> str:
    """The versioned name `name` stands for: an alias's newest version, a version itself.

    Raises UnknownPresetError listing the valid names.
    """
    if name in _PRESETS:
        return name
    if name in _NEWEST:
        return _NEWEST[name]
    raise UnknownPresetError(f"unknown preset {name!r}; choose one of: {', '.join(list_presets())}")


def get_preset(name: str = DEFAULT_PRESET) -> AgentConfig:
    """The preset `name`, a version or an alias (frozen; derive variants with dataclasses.replace).

    Raises UnknownPresetError listing the valid names.
    """
    return _PRESETS[resolve_preset_name(name)]


def stored_preset_name(name: str, agent: Mapping[str, Any]) -> str:
    """The versioned preset a stored run's `name` means, given its stored agent settings (`agent`,
    AgentConfig fields; missing ones at their defaults).

    A versioned name, or any name not in STORED_BARE_NAMES, is returned as it is. A bare name stored
    before names were versioned means one of the versions it could stand for then: the one whose values
    the stored settings match in the fields where those versions differ (a run with overrides: the one
    with the fewest of them different; a tie: the oldest).
    """
    candidates = STORED_BARE_NAMES.get(name)
    if not candidates:
        return name
    settings = {**asdict(AgentConfig()), **agent}
    presets = [(candidate, asdict(_PRESETS[candidate])) for candidate in candidates]
    differing = [key for key in presets[0][1] if len({repr(p[key]) for _, p in presets}) > 1]
    return min(presets, key=lambda item: sum(settings.get(k) != item[1][k] for k in differing))[0]


_FAST_V1 = AgentConfig(
    gamma=0.9, n_step=3, double_dqn=True, lr=2.5e-4, batch_size=32, replay_capacity=100_000,
    learning_starts=1000, train_freq=4, gradient_steps=1, update_mode="steps",
    target_update_interval=250, epsilon_start=1.0, epsilon_end=0.05, epsilon_decay_steps=10_000,
    augment_shift_px=4, aux_weight=0.0, ema_decay=0.0,
)
register_preset("paper-v1", AgentConfig(
    gamma=0.95, n_step=1, double_dqn=False, lr=2.5e-4, batch_size=32, replay_capacity=100_000,
    learning_starts=1000, train_freq=4, gradient_steps=1, update_mode="episode",
    target_update_interval=1000, epsilon_start=0.1, epsilon_end=0.1, epsilon_decay_steps=0,
))
# tuned on random targets (docs/tuning.md): gamma 0.9 and DrQ shifts learn fastest
register_preset("fast-v1", _FAST_V1)
# the auxiliary offset loss (aux_weight 1.0: +11 points on puma560 over 140k-230k steps, +22 on rv6sl over
# 100k-300k); the weight-averaged policy (ema_decay): ahead of its online net at 15 of 20 evaluations over
# 40k-135k (seed 0), ahead of a run without it at 20k-80k (seed 1), 95 % guarded at 115k steps (benchmark)
register_preset("fast-v2", replace(_FAST_V1, aux_weight=1.0, ema_decay=0.9998))
# the randomised episodes are left to the env (module docstring); the agent is fast-v2's until a run under
# randomisation shows other values learn faster there
register_preset("robust-v1", get_preset("fast-v2"))

STORED_BARE_NAMES: Mapping[str, tuple[str, ...]] = {"fast": ("fast-v1", "fast-v2"), "paper": ("paper-v1",)}
"""The versions a bare preset name in a stored run can mean, oldest first: those it named before runs
recorded versioned names. It stays as it is: later versions are recorded by their own names."""
