"""Checkpoints: round trip, every refusal, atomic writes, and bit-identical resume."""

import argparse
import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.agent import DQNAgent
from policies.checkpoint import (
    CheckpointMetadata,
    atomic_write,
    load_checkpoint,
    load_replay,
    load_training_state,
    save_checkpoint,
    save_replay,
    save_training_state,
)
from policies.errors import CheckpointError, PolicyError
from policies.networks import get_network
from policies.observation import Observation
from policies.presets import AgentConfig
from policies.runtime import RuntimeConfig

RUNTIME = RuntimeConfig(threads=1, precision="fp32")
"""How the agents of these tests compute."""

torch.set_num_threads(1)

META = CheckpointMetadata(robot="puma560", action_set="paper", n_actions=6, network="drl1", preset="fast",
                          link_scale=1.05, env_steps=1234, extra={"seed": 3, "curve": [1.0, 2.0]})
TINY = AgentConfig(replay_capacity=300, learning_starts=16, batch_size=8, train_freq=2, n_step=2,
                   target_update_interval=5, lr=1e-3,
                   epsilon_decay_steps=50)


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    weights = get_network("drl1", 6).state_dict()
    return save_checkpoint(tmp_path / "policy.pt", weights, META), weights


def test_round_trip_is_bit_exact(saved) -> None:
    path, weights = saved
    ckpt = load_checkpoint(path, expect={"robot": "puma560", "action_set": "paper", "link_scale": 1.05})
    assert ckpt.metadata == META
    assert ckpt.metadata.code_version  # installed version or the fallback
    assert set(ckpt.weights) == set(weights)
    assert all(torch.equal(ckpt.weights[k], v) for k, v in weights.items())
    net = ckpt.build_network()
    assert all(torch.equal(net.state_dict()[k], v) for k, v in weights.items())
    assert not list(path.parent.glob(".*.tmp")), "no temp file may remain"


def test_expect_mismatch_names_each_field_with_both_values(saved) -> None:
    path, _ = saved
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, expect={"robot": "rv6sl", "action_set": "fine", "network": "drl1"})
    msg = str(info.value)
    assert "robot: checkpoint has 'puma560', expected 'rv6sl'" in msg
    assert "action_set: checkpoint has 'paper', expected 'fine'" in msg
    assert "network" not in msg.split("setup;")[1]
    with pytest.raises(CheckpointError, match="metadata fields are"):
        load_checkpoint(path, expect={"colour": "red"})


def test_truncated_file_is_refused(saved) -> None:
    path, _ = saved
    data = path.read_bytes()
    for keep in (len(data) // 2, 100, 0):
        path.write_bytes(data[:keep])
        with pytest.raises(CheckpointError, match="truncated"):
            load_checkpoint(path)


def test_altered_weight_bytes_fail_the_checksum(saved) -> None:
    path, weights = saved
    data = bytearray(path.read_bytes())
    needle = weights["out.bias"].numpy().tobytes()
    at = data.find(needle)
    assert at > 0
    data[at] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum"):
        load_checkpoint(path)


def test_foreign_files_are_refused(tmp_path: Path) -> None:
    plain = tmp_path / "plain.pt"
    torch.save({"weights": {}}, plain)
    with pytest.raises(CheckpointError, match="not a reach-stack-policy file"):
        load_checkpoint(plain)
    bare = tmp_path / "bare.pt"
    torch.save(get_network("drl1", 6).state_dict(), bare)
    with pytest.raises(CheckpointError, match="not a reach-stack-policy"):
        load_checkpoint(bare)
    pickled = tmp_path / "object.pt"
    torch.save(argparse.Namespace(weights={}), pickled)  # weights_only refuses arbitrary objects
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(pickled)
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        load_checkpoint(tmp_path / "missing.pt")


def test_other_format_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "future.pt"
    torch.save({"format": "reach-stack-policy", "format_version": 99}, path)
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(path)


def test_failed_write_keeps_the_previous_file(saved) -> None:
    path, _ = saved
    before = path.read_bytes()

    def crash(f) -> None:
        f.write(b"partial")
        raise RuntimeError("disk gone")

    with pytest.raises(RuntimeError):
        atomic_write(path, crash)
    assert path.read_bytes() == before
    assert not list(path.parent.glob(".*.tmp"))


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs Linux's /dev/full")
@pytest.mark.parametrize("size", [0, 200_000], ids=["empty", "large"])
def test_a_full_disk_is_a_checkpoint_error_that_keeps_the_previous_file(saved, monkeypatch, size: int) -> None:
    import robots.files

    path, _ = saved
    before = path.read_bytes()
    made: list[Path] = []

    def temp_on_a_full_disk(target: Path) -> tuple[int, Path]:
        fd, tmp = real_create_temp(target)
        os.close(fd)
        made.append(tmp)
        return os.open("/dev/full", os.O_WRONLY), tmp  # every write fails with ENOSPC

    real_create_temp = robots.files._create_temp
    monkeypatch.setattr(robots.files, "_create_temp", temp_on_a_full_disk)
    weights = {"w": torch.zeros(size)}
    with pytest.raises(CheckpointError, match=r"cannot write .*MB free.*--resume") as info:
        save_checkpoint(path, weights, META)
    assert "No space left" in str(info.value) or "unexpected pos" in str(info.value)
    assert path.read_bytes() == before
    assert made and not any(tmp.exists() for tmp in made)


def test_torchs_short_write_error_becomes_a_checkpoint_error_with_the_free_space(saved) -> None:
    path, _ = saved
    before = path.read_bytes()

    def short_write(f) -> None:  # what torch.save raised on a CI machine whose disk had filled up
        f.write(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 166464 vs 166416")

    with pytest.raises(CheckpointError, match=r"unexpected pos .* MB free"):
        atomic_write(path, short_write)
    assert path.read_bytes() == before


def test_unwritable_folder_is_a_checkpoint_error(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(CheckpointError, match="cannot write"):
        save_checkpoint(blocker / "dir" / "p.pt", {}, META)


def test_missing_folders_are_created(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "new" / "dir" / "p.pt", {}, META)
    assert load_checkpoint(path).metadata == META


class ChainEnv:
    """A toy env: frame brightness encodes a position 0..7, reward for moving right, 8-step episodes."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.pos, self.t = 0, 0

    def obs(self) -> np.ndarray:
        frame = np.full((4, 84, 84), 30 * self.pos, np.uint8)
        frame[:, :, : int(self.rng.integers(1, 84))] += 1  # a little noise from the env's own seed
        return frame

    def reset(self) -> np.ndarray:
        self.pos, self.t = int(self.rng.integers(0, 4)), 0
        first = self.obs()
        return np.repeat(first[-1:], 4, axis=0)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool]:
        self.pos = min(max(self.pos + (1 if action == 1 else -1), 0), 7)
        self.t += 1
        return self.obs(), (1.0 if action == 1 else -1.0), self.pos == 7, self.t == 8


def play(agent: DQNAgent, env: ChainEnv, obs: np.ndarray, steps: int) -> tuple[list[int], np.ndarray]:
    actions = []
    for _ in range(steps):
        a = agent.act(Observation(obs), agent.env_steps)
        nxt, r, term, trunc = env.step(a)
        agent.observe(Observation(obs), a, r, Observation(nxt), term, trunc)
        actions.append(a)
        obs = env.reset() if (term or trunc) else nxt
    return actions, obs


@pytest.mark.parametrize("ema_decay", [0.0, 0.95])
def test_resumed_agent_continues_identically(tmp_path: Path, ema_decay: float) -> None:
    config = dataclasses.replace(TINY, ema_decay=ema_decay)
    reference = DQNAgent(config, 2, seed=11, runtime=RUNTIME)
    env = ChainEnv(5)
    first, obs = play(reference, env, env.reset(), 60)
    rest, _ = play(reference, env, obs, 60)

    interrupted = DQNAgent(config, 2, seed=11, runtime=RUNTIME)
    env = ChainEnv(5)
    first_again, obs = play(interrupted, env, env.reset(), 60)
    assert first_again == first
    assert interrupted.updates > 0
    save_training_state(tmp_path / "state.pt", interrupted, META)
    save_replay(tmp_path / "replay.npz", interrupted.replay)
    del interrupted

    resumed = DQNAgent(config, 2, seed=999, runtime=RUNTIME)  # the seed is overwritten by the saved RNG states
    resumed.replay = load_replay(tmp_path / "replay.npz")
    assert load_training_state(tmp_path / "state.pt", resumed, expect={"robot": "puma560"}) == META
    rest_again, _ = play(resumed, env, obs, 60)
    assert rest_again == rest
    assert resumed.updates == reference.updates and resumed.env_steps == reference.env_steps == 120
    for a, b in ((resumed.online, reference.online), (resumed.target, reference.target),
                 (resumed.policy_net, reference.policy_net)):
        assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(),
                                                     strict=True))


def test_training_state_for_another_config_is_refused(tmp_path: Path) -> None:
    agent = DQNAgent(TINY, 2, seed=0, runtime=RUNTIME)
    save_training_state(tmp_path / "state.pt", agent, META)
    other = DQNAgent(dataclasses.replace(TINY, lr=5e-4), 2, seed=0, runtime=RUNTIME)
    with pytest.raises(PolicyError, match="another agent setup"):
        load_training_state(tmp_path / "state.pt", other)
    with pytest.raises(CheckpointError, match="not a reach-stack-policy file .found 'reach-stack-training-state'"):
        load_checkpoint(tmp_path / "state.pt")
    save_checkpoint(tmp_path / "policy.pt", agent.online.state_dict(), META)
    with pytest.raises(CheckpointError, match="not a reach-stack-training-state file"):
        load_training_state(tmp_path / "policy.pt", agent)


def test_damaged_replay_file_is_refused(tmp_path: Path) -> None:
    agent = DQNAgent(TINY, 2, seed=0, runtime=RUNTIME)
    env = ChainEnv(0)
    play(agent, env, env.reset(), 30)
    path = save_replay(tmp_path / "replay.npz", agent.replay)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupted"):
        load_replay(path)
    np.savez_compressed(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(CheckpointError, match="not a reach-stack-replay"):
        load_replay(tmp_path / "other.npz")


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)])
def test_written_files_get_the_permissions_of_a_plain_open_under_the_umask(tmp_path: Path, umask: int,
                                                                           mode: int) -> None:
    import os

    old = os.umask(umask)
    try:
        path = save_checkpoint(tmp_path / "shared.pt", {}, META)
        plain = tmp_path / "plain"
        plain.write_bytes(b"")
    finally:
        assert os.umask(old) == umask  # the write left the process's umask alone
    assert path.stat().st_mode & 0o777 == mode == plain.stat().st_mode & 0o777
