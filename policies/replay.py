"""A replay buffer that stores every 84x84 uint8 frame once, with n-step returns.

Layout: each env stream (one per vectorised env) is a circular store of frames. A transition is
kept at the slot of its observation's newest frame: action, reward, terminated, truncated, and a
flag that the next frame follows in the next slot. Stacked observations are rebuilt at sampling
time from the `frames` newest slots of the same episode; at an episode start the first frame is
repeated, exactly as `FrameStack.reset` does, so a sampled stack never mixes two episodes.

Each slot also records the stream's running frame number (`stamp`), so a stack or an n-step
window that reaches a slot already overwritten by the circular store is recognised and never
sampled. A transition becomes sampleable once its n-step window is complete (n later steps
stored, or the episode ended within them).

n-step targets: with m = min(n, steps to the episode's end), `returns = sum_k gamma^k r_{t+k}`
(k < m), `next_obs` is the observation m steps later and `discounts = gamma^m` unless the episode
*terminated* inside the window (then 0). A truncated episode (step limit) bootstraps from its
final observation.

Auxiliary targets (`aux_dim > 0`): each slot can also hold a float32 vector describing the state
at that frame (e.g. the target's offset from the tool, known in simulation); a sampled batch
carries the one of its observation's newest frame (`Batch.aux`), for auxiliary losses.

Observations are `policies.observation.Observation`s of the buffer's `ObservationSpec`. Where the spec reads
joints, each slot keeps its frame's joint angles; a batch carries those of obs and of next_obs (`Batch.joints`,
`Batch.next_joints`).

Memory: one frame (84*84 = 7056 B) plus 21 B of per-slot fields (and 4 B per aux or joint value),
and one extra frame per episode for its first observation: ~7.1 kB per transition against 56.4 kB for storing `obs` and
`next_obs` stacks naively (see `memory_report`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from policies.errors import ConfigError, ReplayError
from policies.observation import OBSERVATION_SPEC, Observation, ObservationSpec

# Below this acceptance rate of uniform slot draws, sampling switches to an exact validity scan.
_MIN_ACCEPTANCE = 0.5


@dataclass(frozen=True)
class Batch:
    """A sampled minibatch (torch tensors on CPU).

    obs, next_obs: uint8 (B, 4, 84, 84); actions: int64 (B,); returns: float32 (B,) n-step
    discounted reward sums; discounts: float32 (B,) = gamma^m * (1 - terminated), the factor of
    the bootstrapped value of next_obs; aux: float32 (B, aux_dim) at obs, or None (aux_dim 0);
    joints, next_joints: float32 (B, spec.joints) at obs and next_obs, or None (a pixel-only spec);
    stop_values: float32 (B,) the reward a stop action would earn at obs, or None (a buffer without them).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    returns: torch.Tensor
    next_obs: torch.Tensor
    discounts: torch.Tensor
    aux: torch.Tensor | None = None
    joints: torch.Tensor | None = None
    next_joints: torch.Tensor | None = None
    stop_values: torch.Tensor | None = None


_SLOT_FIELDS: dict[str, type] = {
    "stamp": np.int64, "pos": np.int32, "has_next": np.bool_, "action": np.int16,
    "reward": np.float32, "terminated": np.bool_, "truncated": np.bool_,
}
_STREAM_FIELDS = ("cursor", "count", "in_episode")


class ReplayBuffer:
    """Uniform replay over frames stored once, with n-step returns, for one or more env streams.

    capacity: frame slots in all (split evenly over `num_envs` streams); a stream holds about
    `capacity / num_envs * L / (L + 1)` transitions for episodes of L steps.
    n_step >= 1, 0 < gamma <= 1. `rng`: a seeded numpy Generator (or an int seed) for sampling.
    spec: the observations stored (frames, frame size, and the joint angles kept where it reads them).
    aux_dim: length of the per-frame auxiliary vector (0: none).
    stop_values: each frame also holds the reward a stop action would earn in its state (the value of a
    terminal action known without taking it; `policies.agent` trains the stop's Q-value on it).
    Raises ConfigError for bad settings.
    """

    def __init__(self, capacity: int, *, n_step: int = 1, gamma: float = 0.99, num_envs: int = 1,
                 rng: np.random.Generator | int = 0, spec: ObservationSpec = OBSERVATION_SPEC,
                 aux_dim: int = 0, stop_values: bool = False) -> None:
        if num_envs < 1:
            raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
        if aux_dim < 0:
            raise ConfigError(f"aux_dim must be >= 0, got {aux_dim}")
        slots = capacity // num_envs
        if slots < spec.frames + n_step + 1:
            raise ConfigError(
                f"capacity {capacity} too small: each of {num_envs} streams needs at least "
                f"{spec.frames + n_step + 1} frame slots (frames + n_step + 1)"
            )
        if n_step < 1:
            raise ConfigError(f"n_step must be >= 1, got {n_step}")
        if not 0.0 < gamma <= 1.0:
            raise ConfigError(f"gamma must be in (0, 1], got {gamma}")
        self.spec = spec
        self.n_step = n_step
        self.gamma = gamma
        self.num_envs = num_envs
        self.slots = slots
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.frames = np.zeros((num_envs, slots, *spec.slot_shape), dtype=np.uint8)
        self.aux_dim = aux_dim
        self.aux = np.zeros((num_envs, slots, aux_dim), dtype=np.float32)
        self.joints = np.zeros((num_envs, slots, spec.joint_count), dtype=np.float32)
        self.keeps_stop_values = stop_values
        self.stop_values = np.zeros((num_envs, slots if stop_values else 0), dtype=np.float32)
        self._slot = {name: np.zeros((num_envs, slots), dtype=dtype) for name, dtype in _SLOT_FIELDS.items()}
        self._slot["stamp"].fill(-1)
        self._cursor = np.zeros(num_envs, dtype=np.int64)  # next slot to write
        self._count = np.zeros(num_envs, dtype=np.int64)  # frames written so far
        self._in_episode = np.zeros(num_envs, dtype=np.bool_)
        self._stored = 0  # slots holding a transition start (has_next)
        self._powers = gamma ** np.arange(n_step + 1, dtype=np.float64)

    @property
    def capacity(self) -> int:
        """Frame slots in all streams."""
        return self.slots * self.num_envs

    def __len__(self) -> int:
        """Transitions held (an upper bound of the sampleable ones: n-step tails wait for data)."""
        return self._stored

    # -- writing -------------------------------------------------------------------------------

    def add(self, obs: Observation, action: int, reward: float, next_obs: Observation,
            terminated: bool, truncated: bool, env_index: int = 0,
            aux_obs: np.ndarray | None = None, aux_next: np.ndarray | None = None,
            stop_obs: float | None = None, stop_next: float | None = None) -> None:
        """Store one transition of stream `env_index`; only the newest frame of each stack is kept.

        `obs` must continue the stream: the first observation of an episode is its first frame
        repeated (FrameStack.reset), later ones end with the previous `next_obs`'s newest frame.
        With aux_dim > 0, `aux_obs`/`aux_next` are the auxiliary vectors at obs and next_obs
        (`aux_obs` is stored only at an episode's first step); with stop values, `stop_obs`/`stop_next` are
        the rewards a stop would earn at obs and next_obs, likewise.
        Raises ReplayError otherwise, or for a bad env_index, action, aux vector or stop value, and
        ObservationError for an observation that does not fit the buffer's spec.
        """
        if not 0 <= env_index < self.num_envs:
            raise ReplayError(f"env_index {env_index} out of range 0..{self.num_envs - 1}")
        if not 0 <= int(action) <= np.iinfo(np.int16).max:
            raise ReplayError(f"action {action} must be a non-negative action index")
        obs, joints_obs = self._split(obs)
        next_obs, joints_next = self._split(next_obs)
        aux_obs, aux_next = self._checked_aux(aux_obs), self._checked_aux(aux_next)
        stop_obs, stop_next = self._checked_stop(stop_obs), self._checked_stop(stop_next)
        e = env_index
        if not self._in_episode[e]:
            steps = obs.reshape(self.spec.frames, *self.spec.slot_shape)
            if not (steps == steps[-1]).all():
                raise ReplayError(
                    "an episode's first observation must be its first frame repeated (FrameStack.reset); "
                    "if this env's previous episode was cut short, call end_episode(env_index) first"
                )
            self._write_frame(e, self.spec.newest(obs), pos=0, aux=aux_obs, joints=joints_obs, stop=stop_obs)
            self._in_episode[e] = True
        prev = (self._cursor[e] - 1) % self.slots
        if not np.array_equal(self.frames[e, prev], self.spec.newest(obs)):
            raise ReplayError(
                f"obs does not continue stream {e}: its newest frame differs from the previous next_obs; "
                "pass each env's transitions in order with its env_index, or call end_episode first"
            )
        slot = self._slot
        slot["has_next"][e, prev] = True
        slot["action"][e, prev] = action
        slot["reward"][e, prev] = reward
        slot["terminated"][e, prev] = terminated
        slot["truncated"][e, prev] = truncated
        self._stored += 1
        self._write_frame(e, self.spec.newest(next_obs), pos=int(slot["pos"][e, prev]) + 1, aux=aux_next,
                          joints=joints_next, stop=stop_next)
        if terminated or truncated:
            self._in_episode[e] = False

    def _split(self, obs: Observation) -> tuple[np.ndarray, np.ndarray | None]:
        """An observation as checked (pixels spec.shape, joints (spec.joints,) or None). Raises ObservationError."""
        checked = self.spec.batch(obs)
        return checked.pixels[0], None if checked.joints is None else checked.joints[0]

    def _checked_aux(self, aux: np.ndarray | None) -> np.ndarray | None:
        """`aux` as float32 (aux_dim,); None when the buffer keeps no aux. Raises ReplayError."""
        if not self.aux_dim:
            return None
        if aux is None:
            raise ReplayError(f"this buffer keeps aux vectors of {self.aux_dim} values: pass aux_obs and aux_next "
                              "(aux_obs is stored at an episode's first step)")
        vector = np.asarray(aux, dtype=np.float32).reshape(-1)
        if vector.shape != (self.aux_dim,) or not np.isfinite(vector).all():
            raise ReplayError(f"aux vector must be {self.aux_dim} finite values, got {aux!r}")
        return vector

    def _checked_stop(self, value: float | None) -> float | None:
        """`value` as a finite float; None when the buffer keeps no stop values. Raises ReplayError."""
        if not self.keeps_stop_values:
            return None
        if value is None or not np.isfinite(value):
            raise ReplayError(f"this buffer keeps stop values: pass stop_obs and stop_next as finite rewards, "
                              f"got {value!r}")
        return float(value)

    def end_episode(self, env_index: int = 0) -> None:
        """Close stream `env_index`'s episode without a terminal step (e.g. an env reset early).

        Its last n-1 transitions can then never complete an n-step window and are not sampled.
        """
        self._in_episode[env_index] = False

    def _write_frame(self, e: int, frame: np.ndarray, pos: int, aux: np.ndarray | None = None,
                     joints: np.ndarray | None = None, stop: float | None = None) -> None:
        c = self._cursor[e]
        slot = self._slot
        if slot["has_next"][e, c]:
            self._stored -= 1
        self.frames[e, c] = frame
        if aux is not None:
            self.aux[e, c] = aux
        if joints is not None:
            self.joints[e, c] = joints
        if stop is not None:
            self.stop_values[e, c] = stop
        slot["stamp"][e, c] = self._count[e]
        slot["pos"][e, c] = pos
        slot["has_next"][e, c] = False
        self._count[e] += 1
        self._cursor[e] = (c + 1) % self.slots

    # -- sampling ------------------------------------------------------------------------------

    def sample(self, batch_size: int) -> Batch:
        """`batch_size` transitions drawn uniformly (with replacement) from the sampleable ones.

        Raises ReplayError if there is no sampleable transition yet.
        """
        if batch_size < 1:
            raise ReplayError(f"batch_size must be >= 1, got {batch_size}")
        filled = np.minimum(self._count, self.slots)
        total = int(filled.sum())
        chosen: list[np.ndarray] = []
        have = 0
        if total:
            draw = self.rng.integers(0, total, size=batch_size + batch_size // 4 + 4)
            env, idx = self._unflatten(draw, filled)
            ok = self._window(env, idx)[0]
            if ok.mean() >= _MIN_ACCEPTANCE:
                chosen.append(np.stack([env[ok], idx[ok]]))
                have = int(ok.sum())
                while have < batch_size:
                    draw = self.rng.integers(0, total, size=batch_size)
                    env, idx = self._unflatten(draw, filled)
                    ok = self._window(env, idx)[0]
                    chosen.append(np.stack([env[ok], idx[ok]]))
                    have += int(ok.sum())
        if have < batch_size:  # few valid slots: draw exactly among them
            valid = self.valid_positions()
            if not valid.shape[1]:
                raise ReplayError("no sampleable transition yet: add complete n-step windows first")
            chosen = [valid[:, self.rng.integers(0, valid.shape[1], size=batch_size)]]
        env, idx = np.concatenate(chosen, axis=1)[:, :batch_size]
        return self._gather(env, idx)

    def valid_positions(self) -> np.ndarray:
        """`(2, K)` array of (stream, slot) of every sampleable transition (an O(capacity) scan)."""
        env, idx = np.divmod(np.arange(self.capacity), self.slots)
        ok = self._window(env, idx)[0]
        return np.stack([env[ok], idx[ok]])

    def _unflatten(self, flat: np.ndarray, filled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ends = np.cumsum(filled)
        env = np.searchsorted(ends, flat, side="right")
        return env, flat - (ends[env] - filled[env])

    def _stack_ok(self, env: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slots of the stacked observation ending at (env, idx), oldest first, and whether all hold it."""
        back = np.arange(self.spec.frames - 1, -1, -1)
        depth = np.minimum(back[None, :], self._slot["pos"][env, idx][:, None])
        slots = (idx[:, None] - depth) % self.slots
        stamp = self._slot["stamp"]
        ok = (stamp[env[:, None], slots] == stamp[env, idx][:, None] - depth).all(axis=1)
        return slots, ok

    def _window(self, env: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, ...]:
        """Validity, n-step return, discount and next slot of the transitions at (env, idx)."""
        s = self._slot
        ks = np.arange(self.n_step)
        slots = (idx[:, None] + np.arange(self.n_step + 1)[None, :]) % self.slots
        e2 = env[:, None]
        contiguous = s["stamp"][e2, slots] == s["stamp"][env, idx][:, None] + np.arange(self.n_step + 1)
        win = slots[:, :-1]
        done = s["terminated"][e2, win] | s["truncated"][e2, win]
        # step k belongs to the window if no earlier step ended the episode
        used = np.concatenate([np.ones((len(idx), 1), bool), np.cumprod(~done[:, :-1], axis=1).astype(bool)],
                              axis=1)
        step_ok = s["has_next"][e2, win] & contiguous[:, :-1] & contiguous[:, 1:]
        ok = np.where(used, step_ok, True).all(axis=1)
        m = used.sum(axis=1)
        last = win[np.arange(len(idx)), m - 1]
        terminal = s["terminated"][env, last]
        returns = (np.where(used, s["reward"][e2, win], 0.0) * self._powers[ks]).sum(axis=1)
        discounts = np.where(terminal, 0.0, self._powers[m])
        next_idx = slots[np.arange(len(idx)), m]
        ok &= self._stack_ok(env, idx)[1]
        return ok, returns, discounts, next_idx

    def _gather(self, env: np.ndarray, idx: np.ndarray) -> Batch:
        _, returns, discounts, next_idx = self._window(env, idx)
        obs_slots, _ = self._stack_ok(env, idx)
        next_slots, _ = self._stack_ok(env, next_idx)
        e2 = env[:, None]
        return Batch(
            obs=torch.from_numpy(self._stacks(e2, obs_slots)),
            actions=torch.from_numpy(self._slot["action"][env, idx].astype(np.int64)),
            returns=torch.from_numpy(returns.astype(np.float32)),
            next_obs=torch.from_numpy(self._stacks(e2, next_slots)),
            discounts=torch.from_numpy(discounts.astype(np.float32)),
            aux=torch.from_numpy(self.aux[env, idx]) if self.aux_dim else None,
            joints=torch.from_numpy(self.joints[env, idx]) if self.spec.joints else None,
            next_joints=torch.from_numpy(self.joints[env, next_idx]) if self.spec.joints else None,
            stop_values=torch.from_numpy(self.stop_values[env, idx]) if self.keeps_stop_values else None,
        )

    def _stacks(self, env: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """The stacked pixels `(B, *spec.shape)` of the slot rows `slots` `(B, frames)` of streams `env`."""
        stacked = self.frames[env, slots]
        return stacked.reshape(len(stacked), *self.spec.shape) if self.spec.views > 1 else stacked

    # -- memory and persistence ---------------------------------------------------------------

    def memory_report(self, episode_steps: int = 75) -> dict[str, float]:
        """Bytes per transition here vs naive `obs`+`next_obs` stacks, for episodes of `episode_steps`."""
        fields_bytes = sum(np.dtype(t).itemsize for t in _SLOT_FIELDS.values())
        per_slot = (int(np.prod(self.spec.slot_shape)) + fields_bytes
                    + 4 * (self.aux_dim + self.spec.joint_count + int(self.keeps_stop_values)))
        here = per_slot * (episode_steps + 1) / episode_steps
        # naive: obs + next_obs stacks, int64 action, float32 reward, two bool flags
        naive = 2 * int(np.prod(self.spec.shape)) + 8 + 4 + 2
        allocated = self.frames.nbytes + self.aux.nbytes + self.joints.nbytes + self.stop_values.nbytes + sum(
            a.nbytes for a in self._slot.values())
        return {"bytes_per_transition": here, "naive_bytes_per_transition": float(naive),
                "ratio": naive / here, "allocated_bytes": float(allocated)}

    def state_dict(self) -> dict[str, Any]:
        """Plain arrays (filled part only) and settings; `from_state_dict` rebuilds the buffer."""
        used = int(min(self._count.max(), self.slots))
        state: dict[str, Any] = {f"slot_{k}": v[:, :used] for k, v in self._slot.items()}
        state["frames"] = self.frames[:, :used]
        state["aux"] = self.aux[:, :used]
        state["joints"] = self.joints[:, :used]
        state["stop_values"] = self.stop_values[:, :used]
        state.update(cursor=self._cursor, count=self._count, in_episode=self._in_episode)
        settings = {"capacity": self.capacity, "n_step": self.n_step, "gamma": self.gamma,
                    "num_envs": self.num_envs, "spec": self.spec.to_dict(), "stored": self._stored,
                    "aux_dim": self.aux_dim, "stop_values": self.keeps_stop_values,
                    "rng": self.rng.bit_generator.state}
        state["settings"] = np.array(json.dumps(settings))
        return state

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> ReplayBuffer:
        """The buffer saved by `state_dict`. Raises ReplayError for a malformed state.

        The spec is the settings' "spec" table; a state that records the joint count as a separate "joint_dim"
        setting instead of in that table gets it from there (such runs resume as they are).
        """
        try:
            settings = json.loads(str(state["settings"]))
            spec = ObservationSpec.from_dict(settings["spec"])
            if spec.joints is None and settings.get("joint_dim", 0):
                spec = ObservationSpec.from_dict({**settings["spec"], "joints": settings["joint_dim"]})
            buffer = cls(settings["capacity"], n_step=settings["n_step"], gamma=settings["gamma"],
                         num_envs=settings["num_envs"], spec=spec, aux_dim=settings.get("aux_dim", 0),
                         stop_values=settings.get("stop_values", False))
            buffer.rng.bit_generator.state = settings["rng"]
            used = state["frames"].shape[1]
            buffer.frames[:, :used] = state["frames"]
            if buffer.aux_dim:
                buffer.aux[:, :used] = state["aux"]
            if buffer.spec.joints:
                buffer.joints[:, :used] = state["joints"]
            if buffer.keeps_stop_values:
                buffer.stop_values[:, :used] = state["stop_values"]
            for name in _SLOT_FIELDS:
                buffer._slot[name][:, :used] = state[f"slot_{name}"]
            buffer._cursor[:] = state["cursor"]
            buffer._count[:] = state["count"]
            buffer._in_episode[:] = state["in_episode"]
            buffer._stored = int(settings["stored"])
        except (KeyError, ValueError, TypeError) as exc:  # ObservationError is a ValueError
            raise ReplayError(
                f"replay state is malformed ({exc}); delete the replay file to start empty") from exc
        return buffer
