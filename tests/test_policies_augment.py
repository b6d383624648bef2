"""DrQ random-shift augmentation: what it computes, and that updates use it when enabled."""

import dataclasses
import logging

import numpy as np
import torch
import torch.nn.functional as F

from hal.arm import ArmConfig
from hal.loopback import LoopbackArm
from policies.agent import DQNAgent, random_shift
from policies.observation import FrameStack, Observation
from policies.presets import get_preset
from policies.runtime import RuntimeConfig
from robots.catalogue import get_robot

RUNTIME = RuntimeConfig(threads=1, precision="fp32")
"""How the agents of these tests compute."""


def test_random_shift_equals_replicate_pad_and_crop():
    obs = torch.randint(0, 256, (16, 4, 84, 84), dtype=torch.uint8)
    shifted = random_shift(obs, 4, torch.Generator().manual_seed(3))
    offsets = torch.randint(-4, 5, (16, 2), generator=torch.Generator().manual_seed(3)).tolist()
    padded = F.pad(obs.float(), (4, 4, 4, 4), mode="replicate")
    expected = torch.stack([padded[i, :, 4 + dy:88 + dy, 4 + dx:88 + dx] for i, (dy, dx) in enumerate(offsets)])
    assert shifted.dtype == torch.uint8
    assert torch.equal(shifted, expected.to(torch.uint8))


def test_random_shift_moves_content_and_keeps_frames_of_one_observation_aligned():
    obs = torch.zeros((64, 4, 84, 84), dtype=torch.uint8)
    obs[:, :, 40, 40] = 255
    shifted = random_shift(obs, 4, torch.Generator().manual_seed(0))
    peaks = [tuple(np.argwhere(s[0].numpy() == 255)[0]) for s in shifted]
    assert len(set(peaks)) > 10  # samples shift independently
    assert all(max(abs(y - 40), abs(x - 40)) <= 4 for y, x in peaks)
    for s in shifted:  # all stacked frames of one observation shift together
        assert all(torch.equal(s[0], s[k]) for k in range(1, 4))


def _filled_agent(shift: int) -> DQNAgent:
    config = dataclasses.replace(get_preset("fast"), learning_starts=40, batch_size=8, augment_shift_px=shift,
                                 aux_weight=0.0)
    agent = DQNAgent(config, 6, seed=1, runtime=RUNTIME)
    rng = np.random.default_rng(0)
    stack = FrameStack()
    obs = stack.reset(rng.integers(0, 256, (84, 84, 3), dtype=np.uint8))
    for i in range(60):
        nxt = stack.push(rng.integers(0, 256, (84, 84, 3), dtype=np.uint8))
        agent.replay.add(Observation(obs), int(i % 6), 0.1, Observation(nxt), False, False)
        obs = nxt
    return agent


def test_updates_differ_when_augmentation_is_on():
    plain, shifted = _filled_agent(0), _filled_agent(4)
    plain.update()
    shifted.update()
    w_plain = next(plain.online.parameters()).detach()
    w_shift = next(shifted.online.parameters()).detach()
    assert not torch.allclose(w_plain, w_shift)


def test_a_repeated_clamp_is_logged_once(caplog):
    arm = LoopbackArm(get_robot("puma560"), ArmConfig(motion="direct"))
    with arm, caplog.at_level(logging.WARNING, logger="hal.arm"):
        big = np.zeros(6)
        big[0] = np.deg2rad(10)
        for _ in range(40):  # walks into the J1 limit, then presses against it
            arm.send_joint_delta(big)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert arm.last_clamp is not None and arm.last_clamp.limit_clamped == (0,)
    assert len(warnings) == 1
