"""The policies shipped in the package: the right metadata, small files, a stop of their own, and better than
chance on fresh seeds."""

from pathlib import Path

import numpy as np
import pytest

from policies.checkpoint import load_checkpoint
from policies.observation import ObservationSpec
from reach_stack.env import ReachEnv
from reach_stack.evaluate import evaluate
from reach_stack.policy_files import checkpoint_policy, load_policy, policy_env_config, pretrained_path

ROBOTS = ["puma560", "rv6sl"]


@pytest.mark.parametrize("robot", ROBOTS)
def test_a_shipped_policy_exists_for_each_catalogue_robot_with_its_metadata(robot):
    path = pretrained_path(robot)
    assert path.stat().st_size < 8 * 2**20  # "a few MB"
    meta = load_checkpoint(path, expect={"robot": robot}).metadata
    assert (meta.action_set, meta.n_actions, meta.network, meta.link_scale) == ("fine+stop", 13, "drl1", 1.0)
    assert meta.observation == ObservationSpec(joints=3, zoom=4.0) and meta.extra["rig"] == "stand-v1"
    assert meta.extra["targets"] == "random" and meta.env_steps > 0 and not meta.extra["oracle_stop"]
    assert meta.extra["seed_stream"] == "train:0"  # its episodes: nothing eval or deploy draws by default


FINE_TUNE_1_SHA256 = {"puma560": "6b3d91ea7f91ce9a", "rv6sl": "9524ac3cc79d52d2"}
"""The first robust fine-tunes of the nominal files (the shipped files at commit 8575a48), which the shipped files'
fine-tunes started from (docs/results/pretrained.md)."""


@pytest.mark.parametrize("robot", ROBOTS)
def test_a_shipped_policy_was_fine_tuned_under_domain_randomisation_and_averaged_as_documented(robot):
    from reach_stack.randomisation import get_randomisation, trained_randomisation

    meta = load_checkpoint(pretrained_path(robot)).metadata
    assert meta.preset == "robust-v1" and trained_randomisation(meta.extra) == get_randomisation("robust-v1")
    assert meta.extra["init_from"]["sha256"].startswith(FINE_TUNE_1_SHA256[robot])
    assert len(meta.extra["averaged_from"]) == 2  # the mean of two checkpoints (reach-stack average)
    nominal = pretrained_path(robot).parent / "nominal" / f"{robot}.pt"
    assert trained_randomisation(load_checkpoint(nominal).metadata.extra).is_none


@pytest.mark.parametrize("robot", ROBOTS)
def test_a_shipped_policy_stops_by_itself_near_random_targets_and_far_closer_than_chance(robot):
    checkpoint = load_policy("pretrained", robot)
    env = ReachEnv(robot=robot, config=policy_env_config(checkpoint.metadata, "random"))  # its stop ends episodes
    rng = np.random.default_rng(0)
    try:
        trained = evaluate(checkpoint_policy(checkpoint), env, episodes=10, seed=424242)
        chance = evaluate(lambda obs: int(rng.integers(env.action_space.n)), env, episodes=10, seed=424242)
    finally:
        env.close()
    assert trained.ended_by.count("stop") >= 8  # it declares its arrival (the step limit ends the others)
    assert trained.success_rate >= 0.7  # within 2 cm of the simulator's truth where it stopped
    assert trained.final_distances_m.mean() < 0.5 * chance.final_distances_m.mean()


def test_a_shipped_policy_is_refused_for_the_other_robot():
    from policies.errors import CheckpointError

    with pytest.raises(CheckpointError, match="robot"):
        load_checkpoint(pretrained_path("puma560"), expect={"robot": "rv6sl"})


# Random-target episode 600641: the puma560 test policy (tests/policies), greedy, ends 4.1 cm away in a loop;
# with the revisit guard it reaches the target (found by scanning 600613..600652; docs/tuning.md, "The revisit
# guard on by default")
LOOPING_EPISODE = 600641
ORACLE_PUMA = str(Path(__file__).parent / "policies" / "puma560-oracle.pt")


def _eval_cli(tmp_path, *flags: str) -> None:
    from reach_stack.cli import main

    args = ["eval", "--policy", ORACLE_PUMA, "--robot", "puma560", "--episodes", "1", "--seed", str(LOOPING_EPISODE),
            "--record", "0", "--out", str(tmp_path), "--json", "--oracle-stop", *flags]
    assert main(args) == 0


def test_the_revisit_guard_gets_a_looping_policy_out_of_its_loop_and_eval_applies_it_by_default(tmp_path, capsys):
    import json

    _eval_cli(tmp_path, "--no-revisit-guard")
    greedy = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    _eval_cli(tmp_path)
    guarded = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert not greedy["revisit_guard"] and "revised_actions" not in greedy
    assert greedy["success_rate"] == 0.0 and greedy["mean_episode_length"] == 75  # looped to the step limit
    assert guarded["revisit_guard"] and guarded["revised_actions"] >= 1
    assert guarded["success_rate"] == 1.0 and guarded["final_distance_cm_mean"] < 2.0
