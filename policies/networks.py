"""The paper's two Q-networks (Table 1, DRL1 and DRL2) and a registry by name.

Both take a stack of 4 grayscale 84x84 frames as uint8 `(B, 4, 84, 84)` and scale it by 1/255
inside `forward`, so the replay buffer and the camera pipeline never hold float copies.

Layers follow Table 1 of the paper exactly (kernel, stride, filters, ReLU, fc width), except the
output layer: Table 1 lists 18 ReLU units, which is the Atari action count of the DQN the paper
builds on, and a ReLU cannot output the negative Q-values that the +-1 reward produces. Here the
head is one *linear* unit per action of the chosen action set (6 for the paper's set).

Each network is built for an `ObservationSpec` (`network.spec`). Where the spec reads joints (not in the
paper), the arm's measured joint angles, normalised to [-1, 1] over their limits, are concatenated with the
flattened conv features before the hidden fc layer. For a pixel-only spec (the default) the networks are
exactly Table 1's.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import torch
from torch import nn

from policies.errors import ConfigError, UnknownNetworkError
from policies.observation import OBSERVATION_SPEC, ObservationSpec

PIXEL_SCALE = 1.0 / 255.0


def scaled_pixels(obs: torch.Tensor, bf16: bool = False) -> torch.Tensor:
    """uint8 (or 0..255) observations scaled to [0, 1]: float32, or bfloat16 for a trunk under bfloat16
    autocast, cast once per batch instead of by autocast in every network it feeds. Keeps the memory format.

    The bfloat16 values are those of scaling in float32 and casting (0..255 are exact in bfloat16, and
    torch multiplies by the scalar in float32), so the trunk sees the same numbers as with autocast's own
    cast (tests/test_policies_networks.py checks all 256 values).
    """
    if bf16:
        return obs.to(torch.bfloat16) * PIXEL_SCALE
    return obs.float() * PIXEL_SCALE


class QNetwork(nn.Module):
    """A conv trunk, one hidden fc layer and a linear output: uint8 `(B, 4, 84, 84)` -> float32 Q.

    `spec`: the observation it reads (its `joints` feed the hidden layer beside the conv features).
    `forward(obs, bf16_autocast=True)` runs the trunk and hidden layer under CPU bfloat16 autocast;
    the output layer always runs in float32, so Q-values keep full precision for argmax and loss.
    """

    def __init__(self, trunk: nn.Sequential, trunk_features: int, hidden: int, n_actions: int,
                 spec: ObservationSpec = OBSERVATION_SPEC) -> None:
        super().__init__()
        if n_actions < 1:
            raise ConfigError(f"n_actions must be >= 1, got {n_actions}")
        self.n_actions = n_actions
        self.spec = spec
        self.trunk = trunk
        # Flatten stays inside `hidden` (a no-op on the flat input): the state-dict keys of saved policies
        self.hidden = nn.Sequential(nn.Flatten(), nn.Linear(trunk_features + spec.joint_count, hidden), nn.ReLU())
        self.out = nn.Linear(hidden, n_actions)  # linear: Q-values may be negative (module docstring)

    @property
    def feature_size(self) -> int:
        """Width of the hidden layer's output (what the Q head and auxiliary heads read)."""
        return self.out.in_features

    def features(self, obs: torch.Tensor, bf16_autocast: bool = False,
                 joints: torch.Tensor | None = None) -> torch.Tensor:
        """Hidden-layer features `(B, feature_size)` float32 of a batch of uint8 (or 0..255) observations
        and, for a network whose spec reads joints, their normalised joint angles `(B, spec.joints)`.

        Raises ConfigError when `joints` is missing (or given) against the network's spec.
        """
        return self.features_of_pixels(scaled_pixels(obs, bf16_autocast), bf16_autocast, joints)

    def features_of_pixels(self, pixels: torch.Tensor, bf16_autocast: bool = False,
                           joints: torch.Tensor | None = None) -> torch.Tensor:
        """`features` of observations already scaled by `scaled_pixels` (so that one batch scaled once can
        feed several networks)."""
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16_autocast):
            flat = self.trunk(pixels).flatten(1)
            if self.spec.joints is None:
                return self.hidden(self._with_joints(flat, joints)).float()
        # joint angles stay float32: bfloat16's 8-bit mantissa would round them to ~1 deg near the limits
        return self.hidden(self._with_joints(flat.float(), joints)).float()

    def forward(self, obs: torch.Tensor, bf16_autocast: bool = False,
                joints: torch.Tensor | None = None) -> torch.Tensor:
        """Q-values `(B, n_actions)` float32 for a batch of uint8 (or float 0..255) observations
        (and their joint angles, for a network with joint input)."""
        return self.q_of_pixels(scaled_pixels(obs, bf16_autocast), bf16_autocast, joints)

    def q_of_pixels(self, pixels: torch.Tensor, bf16_autocast: bool = False,
                    joints: torch.Tensor | None = None) -> torch.Tensor:
        """`forward` of observations already scaled by `scaled_pixels`."""
        return self.out(self.features_of_pixels(pixels, bf16_autocast, joints))

    def _with_joints(self, flat: torch.Tensor, joints: torch.Tensor | None) -> torch.Tensor:
        if self.spec.joints is None:
            if joints is not None:
                raise ConfigError("this network has no joint input: pass pixels only")
            return flat
        if joints is None or tuple(joints.shape) != (flat.shape[0], self.spec.joints):
            got = None if joints is None else tuple(joints.shape)
            raise ConfigError(f"this network takes {self.spec.joints} joint angles per observation beside the "
                              f"pixels, got {got}")
        return torch.cat([flat, joints.float()], dim=1)


def _drl1(n_actions: int, spec: ObservationSpec = OBSERVATION_SPEC) -> QNetwork:
    """Table 1, smaller network: conv 8x8/4 32 -> conv 4x4/2 64 -> fc 256 -> n_actions."""
    channels = spec.frames * spec.views
    trunk = nn.Sequential(
        nn.Conv2d(channels, 32, kernel_size=8, stride=4), nn.ReLU(),  # 20x20x32
        nn.Conv2d(32, 64, kernel_size=4, stride=2), nn.ReLU(),  # 9x9x64
    )
    return QNetwork(trunk, 9 * 9 * 64, 256, n_actions, spec)


def _drl2(n_actions: int, spec: ObservationSpec = OBSERVATION_SPEC) -> QNetwork:
    """Table 1, larger network: conv 8x8/4 32 -> 4x4/2 64 -> 3x3/1 64 -> fc 512 -> n_actions."""
    channels = spec.frames * spec.views
    trunk = nn.Sequential(
        nn.Conv2d(channels, 32, kernel_size=8, stride=4), nn.ReLU(),  # 20x20x32
        nn.Conv2d(32, 64, kernel_size=4, stride=2), nn.ReLU(),  # 9x9x64
        nn.Conv2d(64, 64, kernel_size=3, stride=1), nn.ReLU(),  # 7x7x64
    )
    return QNetwork(trunk, 7 * 7 * 64, 512, n_actions, spec)


_REGISTRY: dict[str, Callable[..., QNetwork]] = {"drl1": _drl1, "drl2": _drl2}


def register_network(name: str, factory: Callable[..., QNetwork]) -> None:
    """Add a network factory under `name`: `factory(n_actions) -> QNetwork` for the paper's pixel observation, or
    `factory(n_actions, spec) -> QNetwork` for one built for an `ObservationSpec` (joint input, another frame
    count)."""
    _REGISTRY[name] = factory


def list_networks() -> list[str]:
    """The registered network names, sorted."""
    return sorted(_REGISTRY)


def get_network(name: str, n_actions: int, spec: ObservationSpec = OBSERVATION_SPEC) -> QNetwork:
    """A freshly initialised network `name` with `n_actions` outputs for observations of `spec`.

    Raises UnknownNetworkError (listing the valid names), ConfigError for n_actions < 1, for pixels other
    than 84 x 84, or for a spec other than the paper's to a network whose factory takes n_actions only.
    """
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise UnknownNetworkError(
            f"unknown network {name!r}; choose one of: {', '.join(list_networks())}"
        ) from None
    if spec.frame_shape != OBSERVATION_SPEC.frame_shape:
        raise ConfigError(f"the networks read {OBSERVATION_SPEC.height} x {OBSERVATION_SPEC.width} frames, the spec "
                          f"has {spec.height} x {spec.width}: build the observation with the default frame size")
    if spec == OBSERVATION_SPEC:
        return factory(n_actions)  # one-argument factories (pixels only) keep working
    if len(inspect.signature(factory).parameters) < 2:
        raise ConfigError(f"network {name!r} reads the paper's observation only (its factory takes n_actions "
                          f"only), not {spec}: train it without --joint-input")
    return factory(n_actions, spec)
