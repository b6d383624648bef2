"""`DQNAgent`: online and target Q-networks, replay, Double DQN n-step targets, epsilon-greedy.

One update (`update`): sample a batch, target `y = R + discount * Q_target(s', a*)` with
`a* = argmax_a Q_online(s', a)` (Double DQN; plain DQN takes the target net's max), Huber loss
(smooth_l1) on `Q_online(s, a)`, Adam, global gradient-norm clipping; the target net is copied
every `target_update_interval` updates (or Polyak-averaged after each update when tau < 1).

Cadence (`observe`): once the buffer holds `learning_starts` transitions, every `train_freq`
env steps owe `gradient_steps` updates; `update_mode="steps"` runs them at once,
`"episode"` defers them to the next episode end (the paper updates after each episode).

Auxiliary loss (`aux_weight > 0`, `aux_dim > 0`): a linear head on the hidden features regresses
a per-frame vector the simulator knows (the trainer gives the target's offset from the tool), and
`aux_weight * MSE` is added to the TD loss. It shapes the features only during training: the head
is not part of the policy checkpoint, so acting and deployment still use pixels alone.

Observations: `policies.observation.Observation`s (one step) and `ObservationBatch`es (vectorised envs) of the
agent's `ObservationSpec` (`observation=`, the env's `observation_spec`). Where the spec reads joints, the replay
keeps each frame's joint angles and the networks read them beside the conv features, for acting and for both
sides of the TD target.

A NaN/inf loss, Q-value or gradient norm raises NonFiniteError *before* the optimizer step, so
the weights stay those of the last good update.

Speed: the update's precision, memory format and torch threads (`runtime=`, a
`policies.runtime.RuntimeConfig` beside the AgentConfig) are chosen for the CPU the agent runs on where it
leaves them None (`self.tuning`, policies.update_variant: bfloat16 only where it is native, the rest by a
timed trial); fused Adam saves a few ms per update on DRL1's 1.3M fc weights; acting runs
in float32 under torch.inference_mode whatever the update's precision.
"""

from __future__ import annotations

import copy
import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policies.errors import ConfigError, NonFiniteError, PolicyError
from policies.networks import QNetwork, get_network, scaled_pixels
from policies.numerics import SWEEP_EVERY_UPDATES, optimizer_moments, zero_subnormals_
from policies.observation import OBSERVATION_SPEC, Observation, ObservationBatch, ObservationSpec
from policies.policy import QNetworkPolicy, network_q_values
from policies.presets import AgentConfig
from policies.replay import Batch, ReplayBuffer
from policies.runtime import AUTO_RUNTIME, RuntimeConfig, split_agent_fields
from policies.update_variant import UpdateTuning, VariantRequest, choose_update_tuning


def linear_epsilon(step: int, start: float, end: float, decay_steps: int) -> float:
    """Epsilon at env `step`: linear from `start` to `end` over `decay_steps`, then `end`."""
    if decay_steps <= 0 or step >= decay_steps:
        return end
    return start + (end - start) * max(step, 0) / decay_steps


def random_shift(obs: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """DrQ augmentation: shift each (C, H, W) observation by up to `pad` pixels, edge pixels replicated.

    Equal to replicate-padding by `pad` and cropping at a random offset. The same shift applies to
    all stacked frames of one observation; samples shift independently. One gather on uint8 (<1 ms).
    """
    b, c, h, w = obs.shape
    offsets = torch.randint(-pad, pad + 1, (b, 2), generator=generator)
    rows = (torch.arange(h)[None, :] + offsets[:, :1]).clamp_(0, h - 1)
    cols = (torch.arange(w)[None, :] + offsets[:, 1:]).clamp_(0, w - 1)
    index = (rows[:, :, None] * w + cols[:, None, :]).reshape(b, 1, h * w).expand(b, c, h * w)
    return torch.gather(obs.reshape(b, c, h * w), 2, index).reshape(b, c, h, w)


class DQNAgent:
    """A DQN agent for `n_actions` discrete actions over observations of `observation` (default: the paper's
    `(4, 84, 84)` uint8 pixels).

    seed: the one seed of the agent's randomness (network init, exploration, replay sampling).
    num_envs: replay streams, one per vectorised env (`observe_batch`).
    aux_dim: length of the auxiliary vector passed to `observe` (used when config.aux_weight > 0).
    stop_action: the index of an action that ends the episode with a reward known in every state (the
    policy's declared arrival), or None. Its Q-value is then trained on every sampled state toward the
    reward a stop there would earn (passed to `observe` as stop_obs/stop_next), not only where it was taken,
    and exploration never draws it at random: a random stop would cut episodes short.
    runtime: how updates compute (threads, precision, memory format); its None fields are chosen for this CPU.
    tuning: how updates run (the variant and the subnormal sweep), when already chosen; default: chosen for
    this CPU from `runtime`. Calls torch.set_num_threads with the chosen thread count (a process-wide setting).
    sweep_subnormals: zero the subnormal entries of the optimizer state every few updates (None: where the
    CPU's subnormal arithmetic is measured slow; policies.numerics, policies.cpu).
    Raises ConfigError when aux_weight > 0 but aux_dim is 0.
    """

    def __init__(self, config: AgentConfig, n_actions: int, *, seed: int = 0, num_envs: int = 1,
                 aux_dim: int = 0, observation: ObservationSpec = OBSERVATION_SPEC,
                 sweep_subnormals: bool | None = None, runtime: RuntimeConfig = AUTO_RUNTIME,
                 tuning: UpdateTuning | None = None, stop_action: int | None = None) -> None:
        if stop_action is not None and not 0 <= stop_action < n_actions:
            raise ConfigError(f"stop_action must be an action index in 0..{n_actions - 1}, got {stop_action}")
        if stop_action is not None and n_actions < 2:
            raise ConfigError("an agent with a stop action needs at least one other action to explore with")
        if config.aux_weight > 0 and aux_dim < 1:
            raise ConfigError("aux_weight > 0 (the fast preset's auxiliary loss) needs aux_dim >= 1, the length of "
                              "the per-frame auxiliary vector you will pass to observe(); without one, set "
                              "aux_weight=0 (dataclasses.replace(config, aux_weight=0.0))")
        self.config = config
        self.n_actions = n_actions
        self.stop_action = stop_action
        self._explore_actions = np.asarray([a for a in range(n_actions) if a != stop_action], dtype=np.int64)
        self.aux_dim = aux_dim if config.aux_weight > 0 else 0
        self.observation_spec = observation
        self.tuning = tuning or choose_update_tuning(VariantRequest(
            network=config.network, n_actions=n_actions, observation=observation, batch_size=config.batch_size,
            aux_dim=self.aux_dim, bf16=runtime.bf16, channels_last=runtime.channels_last,
            threads=runtime.threads, sweep_subnormals=sweep_subnormals))
        self.sweep_subnormals = self.tuning.sweep_subnormals
        self._bf16 = self.tuning.variant.bf16
        torch.set_num_threads(self.tuning.variant.threads)
        init_seq, explore_seq, replay_seq = np.random.SeedSequence(seed).spawn(3)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(init_seq.generate_state(1)[0]))
            self.online: QNetwork = get_network(config.network, n_actions, observation)
            self.aux_head = nn.Linear(self.online.feature_size, self.aux_dim) if self.aux_dim else None
        self._memory_format = torch.channels_last if self.tuning.variant.channels_last else torch.contiguous_format
        self.online.to(memory_format=self._memory_format)
        self.target: QNetwork = copy.deepcopy(self.online).requires_grad_(False)
        # the policy that is evaluated and saved: an average of the online weights (acting explores with online)
        self.ema: QNetwork | None = (copy.deepcopy(self.online).requires_grad_(False) if config.ema_decay > 0
                                     else None)
        if self.ema is not None and any(True for _ in self.online.buffers()):
            raise ConfigError(f"ema_decay averages parameters only, but network {config.network!r} has buffers")
        self.optimizer = torch.optim.Adam(self._trained_parameters(), lr=config.lr, eps=config.adam_eps,
                                          fused=True)
        self.explore_rng = np.random.default_rng(explore_seq)
        self._aug_gen = torch.Generator().manual_seed(int(explore_seq.generate_state(1)[0]) ^ 0x5EED)
        self.replay = ReplayBuffer(config.replay_capacity, n_step=config.n_step, gamma=config.gamma,
                                   num_envs=num_envs, rng=np.random.default_rng(replay_seq), spec=observation,
                                   aux_dim=self.aux_dim, stop_values=stop_action is not None)
        self.env_steps = 0
        self.updates = 0
        self.episodes = 0
        self._steps_since_owed = 0
        self._owed_updates = 0

    # -- acting --------------------------------------------------------------------------------

    def epsilon(self, step: int) -> float:
        """Exploration probability at env `step` (the config's linear schedule)."""
        c = self.config
        return linear_epsilon(step, c.epsilon_start, c.epsilon_end, c.epsilon_decay_steps)

    @property
    def policy_net(self) -> QNetwork:
        """The network that is evaluated and saved as the policy: the weight average when
        `ema_decay` > 0, else the online network."""
        return self.online if self.ema is None else self.ema

    def q_values(self, obs: Observation | ObservationBatch, network: QNetwork | None = None) -> np.ndarray:
        """Q-values `(B, n_actions)` of `network` (default: the online one) for one observation (B = 1) or a batch.

        Raises ObservationError for an observation of another spec, NonFiniteError for NaN/inf outputs.
        """
        return network_q_values(self.online if network is None else network, obs, self._memory_format)

    def policy(self, network: QNetwork | None = None) -> QNetworkPolicy:
        """The greedy policy of `network` (default: `policy_net`, the one evaluated and saved), acting as
        the agent does (its memory format, float32, inference mode)."""
        return QNetworkPolicy(network or self.policy_net, self._memory_format)

    def act(self, obs: Observation, step: int, greedy: bool = False) -> int:
        """An epsilon-greedy action of the online network for one observation (greedy=True: no exploration)."""
        return int(self.act_batch(self.observation_spec.batch(obs), step, greedy)[0])

    def act_batch(self, obs: ObservationBatch, step: int, greedy: bool = False) -> np.ndarray:
        """Epsilon-greedy actions int64 `(B,)` for a batch of observations, epsilon at env `step`.

        Raises ObservationError for observations of another spec."""
        batch = self.observation_spec.batch(obs)
        n = len(batch)
        explore = np.zeros(n, bool) if greedy else self.explore_rng.random(n) < self.epsilon(step)
        random_actions = (self._explore_actions[self.explore_rng.integers(0, len(self._explore_actions), size=n)]
                          if explore.any() else None)
        actions = np.empty(n, dtype=np.int64)
        if not explore.all():
            actions[~explore] = self.q_values(batch.select(~explore)).argmax(axis=1)
        if random_actions is not None:
            actions[explore] = random_actions[explore]
        return actions

    # -- learning ------------------------------------------------------------------------------

    def _trained_parameters(self) -> list[nn.Parameter]:
        """The online network's parameters and the auxiliary head's (when there is one)."""
        head = list(self.aux_head.parameters()) if self.aux_head is not None else []
        return [*self.online.parameters(), *head]

    def observe(self, obs: Observation, action: int, reward: float, next_obs: Observation,
                terminated: bool, truncated: bool, env_index: int = 0,
                aux_obs: np.ndarray | None = None, aux_next: np.ndarray | None = None,
                stop_obs: float | None = None, stop_next: float | None = None) -> list[dict[str, float]]:
        """Store one env step and run the updates the cadence calls for; returns their stats.

        aux_obs/aux_next: the auxiliary vectors at obs and next_obs (needed when aux_dim > 0);
        stop_obs/stop_next: the rewards a stop would earn there (needed with a stop action).
        """
        self.replay.add(obs, action, reward, next_obs, terminated, truncated, env_index,
                        aux_obs=aux_obs, aux_next=aux_next, stop_obs=stop_obs, stop_next=stop_next)
        ended = bool(terminated or truncated)
        self._count_step(ended)
        return self._pay_updates(ended)

    def observe_batch(self, obs: ObservationBatch, actions: np.ndarray, rewards: np.ndarray,
                      next_obs: ObservationBatch, terminated: np.ndarray, truncated: np.ndarray,
                      aux_obs: np.ndarray | None = None, aux_next: np.ndarray | None = None
                      ) -> list[dict[str, float]]:
        """`observe` for one step of `num_envs` vectorised envs (row i is env i; aux rows likewise)."""
        ended_any = False
        for i in range(len(actions)):
            self.replay.add(obs.row(i), int(actions[i]), float(rewards[i]), next_obs.row(i),
                            bool(terminated[i]), bool(truncated[i]), env_index=i,
                            aux_obs=None if aux_obs is None else aux_obs[i],
                            aux_next=None if aux_next is None else aux_next[i])
            ended = bool(terminated[i] or truncated[i])
            ended_any |= ended
            self._count_step(ended)
        return self._pay_updates(ended_any)

    def _count_step(self, episode_ended: bool) -> None:
        c = self.config
        self.env_steps += 1
        self.episodes += int(episode_ended)
        if len(self.replay) >= max(c.learning_starts, c.batch_size):
            self._steps_since_owed += 1
            if self._steps_since_owed >= c.train_freq:
                self._steps_since_owed = 0
                self._owed_updates += c.gradient_steps

    def _pay_updates(self, episode_ended: bool) -> list[dict[str, float]]:
        if self.config.update_mode == "episode" and not episode_ended:
            return []
        stats = []
        while self._owed_updates > 0:
            stats.append(self.update())
            self._owed_updates -= 1
        return stats

    def update(self) -> dict[str, float]:
        """One gradient step on a sampled batch; returns loss, q_mean, grad_norm (and aux_loss).

        Raises NonFiniteError (weights untouched) for a NaN/inf loss, Q-value or gradient norm,
        ReplayError when the buffer holds no sampleable transition.
        """
        batch = self.replay.sample(self.config.batch_size)
        loss, q, aux_loss = self._loss(batch)
        if not (torch.isfinite(loss) and torch.isfinite(q).all()):
            raise NonFiniteError(
                f"non-finite loss ({loss.item()}) or Q-values at update {self.updates}; training stopped, "
                "the last saved checkpoint is the last good one (lower lr or check the rewards)"
            )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self._trained_parameters(), self.config.max_grad_norm)
        if not torch.isfinite(grad_norm):
            raise NonFiniteError(f"non-finite gradient norm at update {self.updates}; training stopped")
        self.optimizer.step()
        self.updates += 1
        if self.sweep_subnormals and self.updates % SWEEP_EVERY_UPDATES == 0:
            zero_subnormals_(optimizer_moments(self.optimizer))
        self._update_target()
        self._update_ema()
        stats = {"loss": loss.item(), "q_mean": q.mean().item(), "grad_norm": grad_norm.item()}
        if aux_loss is not None:
            stats["aux_loss"] = aux_loss.item()
        return stats

    def _loss(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Total loss, Q_online(s) and the auxiliary MSE (None without an aux head).

        Total = Huber loss of Q_online(s, a) against the (Double) DQN n-step target
        (+ with a stop action, the Huber loss of Q_online(s, stop) against the known stop reward at s)
        + aux_weight * MSE of the aux head's prediction of `batch.aux`.
        """
        fmt, bf16 = self._memory_format, self._bf16
        obs_u8, next_u8 = batch.obs, batch.next_obs
        if self.config.augment_shift_px:
            shift = self.config.augment_shift_px
            obs_u8, next_u8 = random_shift(obs_u8, shift, self._aug_gen), random_shift(next_u8, shift, self._aug_gen)
        obs = scaled_pixels(obs_u8.contiguous(memory_format=fmt), bf16)
        next_obs = scaled_pixels(next_u8.contiguous(memory_format=fmt), bf16)  # scaled once for both nets
        with torch.no_grad():
            next_q_target = self.target.q_of_pixels(next_obs, bf16, batch.next_joints)
            if self.config.double_dqn:
                best = self.online.q_of_pixels(next_obs, bf16, batch.next_joints).argmax(dim=1, keepdim=True)
                next_value = next_q_target.gather(1, best).squeeze(1)
            else:
                next_value = next_q_target.max(dim=1).values
            target = batch.returns + batch.discounts * next_value
        features = self.online.features_of_pixels(obs, bf16, batch.joints)
        q = self.online.out(features)
        q_taken = q.gather(1, batch.actions[:, None]).squeeze(1)
        loss = F.smooth_l1_loss(q_taken, target, beta=self.config.huber_delta)
        if self.stop_action is not None:
            if batch.stop_values is None:
                raise PolicyError("the agent has a stop action but its replay buffer keeps no stop values")
            loss = loss + self._stop_value_loss(q[:, self.stop_action], batch.stop_values)
        if self.aux_head is None:
            return loss, q.detach(), None
        if batch.aux is None:
            raise PolicyError("the agent has an aux head but its replay buffer keeps no aux vectors")
        aux_loss = F.mse_loss(self.aux_head(features), batch.aux)
        return loss + self.config.aux_weight * aux_loss, q.detach(), aux_loss.detach()

    def _stop_value_loss(self, q_stop: torch.Tensor, stop_values: torch.Tensor) -> torch.Tensor:
        """Huber loss of the stop's Q-values against the known stop rewards, samples above the batch's lowest
        stop value (near the target, rare) weighted by 1 + stop_upweight."""
        per_sample = F.smooth_l1_loss(q_stop, stop_values, beta=self.config.huber_delta, reduction="none")
        weights = 1.0 + self.config.stop_upweight * (stop_values > stop_values.min()).float()
        return (weights * per_sample).sum() / weights.sum()

    def _update_target(self) -> None:
        c = self.config
        if c.tau < 1.0:
            with torch.no_grad():
                for t, o in zip(self.target.parameters(), self.online.parameters(), strict=True):
                    t.lerp_(o, c.tau)
        elif self.updates % c.target_update_interval == 0:
            self.sync_target()

    def _update_ema(self) -> None:
        """Move the policy average toward the online weights: ema = d * ema + (1 - d) * online, with
        d = min(ema_decay, (1 + updates) / (10 + updates)): the warm-up keeps early averages from holding
        on to the random initial weights (the average spans about a tenth of the updates so far, at most
        1 / (1 - ema_decay) updates)."""
        if self.ema is None:
            return
        decay = min(self.config.ema_decay, (1 + self.updates) / (10 + self.updates))
        with torch.no_grad():
            for e, o in zip(self.ema.parameters(), self.online.parameters(), strict=True):
                e.lerp_(o, 1.0 - decay)

    def load_weights(self, weights: Mapping[str, torch.Tensor]) -> None:
        """Start from a policy's weights (a state dict): the online, target and averaged networks all get
        them (a fine-tune). Raises RuntimeError (torch) for weights of another network."""
        for net in (self.online, self.target, self.ema):
            if net is not None:
                net.load_state_dict(weights)

    def sync_target(self) -> None:
        """Copy the online weights into the target network."""
        self.target.load_state_dict(self.online.state_dict())

    def forget_owed_updates(self) -> None:
        """Drop the updates owed to replay data that is gone (a resume without the saved replay); updates
        start again once the new buffer holds `learning_starts` transitions."""
        self._owed_updates = 0
        self._steps_since_owed = 0

    # -- state ---------------------------------------------------------------------------------

    def training_state(self) -> dict[str, Any]:
        """Everything but the replay data needed to resume bit-identically (tensors, plain types)."""
        np_global = np.random.get_state(legacy=False)
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            **({"aux_head": self.aux_head.state_dict()} if self.aux_head is not None else {}),
            **({"ema": self.ema.state_dict()} if self.ema is not None else {}),
            "optimizer": self.optimizer.state_dict(),
            "config": self.config.to_dict(),
            "n_actions": self.n_actions,
            "observation": self.observation_spec.to_dict(),
            "counters": {"env_steps": self.env_steps, "updates": self.updates, "episodes": self.episodes,
                         "steps_since_owed": self._steps_since_owed, "owed_updates": self._owed_updates},
            "rng": {
                "explore": self.explore_rng.bit_generator.state,
                "replay": self.replay.rng.bit_generator.state,
                "numpy_global": {**np_global, "state": {"key": np_global["state"]["key"].tolist(),
                                                        "pos": int(np_global["state"]["pos"])}},
                "python": random.getstate(),
                "torch": torch.get_rng_state(),
                "augment": self._aug_gen.get_state(),
            },
        }

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Restore `training_state()` output. Raises PolicyError if it is for another setup."""
        if state["n_actions"] != self.n_actions:
            raise PolicyError(f"training state is for {state['n_actions']} actions, this agent has {self.n_actions}; "
                              "resume with the run's saved config")
        stored, current = _with_defaults(state["config"]), self.config.to_dict()
        differ = sorted(k for k in current if stored.get(k) != current[k])
        if differ:
            raise PolicyError(
                "training state is for another agent setup: "
                + ", ".join(f"{k} saved {stored.get(k)!r}, here {current[k]!r}" for k in differ)
                + "; resume with the run's saved config"
            )
        if (self.replay.n_step, self.replay.gamma) != (self.config.n_step, self.config.gamma):
            raise PolicyError(
                f"the replay buffer has n_step={self.replay.n_step}, gamma={self.replay.gamma} but the config "
                f"{self.config.n_step}, {self.config.gamma}; delete the replay file or use the run's config"
            )
        stored_spec = _stored_observation(state)
        if stored_spec != self.observation_spec or self.replay.spec != self.observation_spec:
            raise PolicyError(
                f"the training state observes {stored_spec} and the replay {self.replay.spec}, but the agent "
                f"{self.observation_spec}; resume with the run's saved config"
            )
        if self.replay.aux_dim != self.aux_dim:
            raise PolicyError(
                f"the replay buffer keeps aux vectors of {self.replay.aux_dim} values but the agent needs "
                f"{self.aux_dim}; delete the replay file or use the run's config"
            )
        if self.replay.keeps_stop_values != (self.stop_action is not None):
            raise PolicyError("the replay buffer and the agent disagree on the stop action's values; delete the "
                              "replay file or use the run's config")
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        if self.aux_head is not None:
            self.aux_head.load_state_dict(state["aux_head"])
        if self.ema is not None:
            self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        counters = state["counters"]
        self.env_steps, self.updates, self.episodes = (counters["env_steps"], counters["updates"],
                                                       counters["episodes"])
        self._steps_since_owed = counters["steps_since_owed"]
        self._owed_updates = counters["owed_updates"]
        rng = state["rng"]
        self.explore_rng.bit_generator.state = rng["explore"]
        self.replay.rng.bit_generator.state = rng["replay"]
        np_global = dict(rng["numpy_global"])
        np_global["state"] = {"key": np.asarray(np_global["state"]["key"], dtype=np.uint32),
                              "pos": np_global["state"]["pos"]}
        np.random.set_state(np_global)
        random.setstate(rng["python"])
        torch.set_rng_state(rng["torch"])
        if "augment" in rng:
            self._aug_gen.set_state(rng["augment"])


def _stored_observation(state: Mapping[str, Any]) -> ObservationSpec:
    """The observation spec of a `training_state()`: its "observation" table, or for a state that records only
    a "joint_dim" count (0: pixels only), the paper's pixels with that many joints."""
    if "observation" in state:
        return ObservationSpec.from_dict(state["observation"])
    return ObservationSpec(joints=int(state.get("joint_dim", 0)) or None)


def _with_defaults(config: dict[str, Any]) -> dict[str, Any]:
    """A stored AgentConfig dict with fields added since it was saved filled in and runtime fields it may
    hold left out (`policies.runtime.split_agent_fields`: a resume computes as its own runtime says).

    Raises PolicyError for a field this version does not know.
    """
    try:
        return AgentConfig(**split_agent_fields(config)[0]).to_dict()
    except (TypeError, ConfigError) as exc:
        raise PolicyError(f"training state holds an agent config this version cannot read ({exc})") from exc
