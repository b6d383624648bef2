"""Episode seed streams: disjoint by construction across purposes and run seeds, decodable, and the
evaluations of a run drawn from its own streams (reach_stack.seeds)."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from reach_stack.errors import ReachError
from reach_stack.seeds import MAX_RUN_SEED, Purpose, SeedStream, stream_of, training_overlap

STREAMED = [p for p in Purpose if p is not Purpose.EXPLICIT]


@given(st.sampled_from(STREAMED), st.sampled_from(STREAMED), st.integers(0, MAX_RUN_SEED),
       st.integers(0, MAX_RUN_SEED), st.integers(0, 10**6), st.integers(0, 10**6))
def test_two_streams_share_a_seed_only_when_they_are_the_same_stream(p1, p2, r1, r2, i1, i2):
    a, b = SeedStream(p1, r1).seed(i1), SeedStream(p2, r2).seed(i2)
    assert (a == b) == ((p1, r1, i1) == (p2, r2, i2))
    assert stream_of(a) == (p1, r1, i1)


def test_run_seeds_zero_and_one_share_no_evaluation_target():
    zero, one = SeedStream(Purpose.TRAIN_EVAL, 0).seeds(100), SeedStream(Purpose.TRAIN_EVAL, 1).seeds(100)
    assert not set(zero) & set(one)


def test_explicit_seeds_count_up_from_the_given_one_as_documented_seed_sets_need():
    assert SeedStream.explicit(98765).seeds(3) == [98765, 98766, 98767]
    assert stream_of(98765) == (Purpose.EXPLICIT, 98765, 0)
    assert not set(SeedStream.explicit(0).seeds(1000)) & set(SeedStream(Purpose.TRAIN, 0).seeds(1000))


def test_a_stream_is_named_in_reports():
    stream = SeedStream(Purpose.HELDOUT, 3)
    assert stream.describe() == "heldout:3"
    assert json.loads(json.dumps(stream.to_dict()))["purpose"] == "heldout"
    with pytest.raises(ReachError, match="0..16777215"):
        SeedStream(Purpose.TRAIN, MAX_RUN_SEED + 1)


def test_training_overlap_finds_the_run_stream_and_legacy_seed_plus_episode_seeds():
    train = SeedStream(Purpose.TRAIN, 2).seeds(5)
    assert training_overlap(train, run_seed=2) == train
    assert training_overlap(train, run_seed=3) == []
    assert training_overlap([10, 500, 5000], run_seed=0, legacy_episodes=1000) == [10, 500]


def test_a_run_trains_and_evaluates_on_its_own_streams_and_reports_a_held_out_evaluation(tiny_training, tmp_path):
    from policies.checkpoint import load_checkpoint

    result, _ = tiny_training.train(tmp_path / "run", steps=150, heldout_episodes=2, seed=5)
    meta = load_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt").metadata
    assert meta.extra["seed_stream"] == "train:5" and meta.extra["episodes"] >= 1
    summary = json.loads((tmp_path / "run" / "eval_summary.json").read_text())
    assert summary["heldout"]["greedy"]["seed_stream"] == "heldout:5"
    assert summary["heldout"]["greedy"]["episodes"] == 2 and "stops" in summary["heldout"]["guarded"]
    assert result.heldout == summary["heldout"]


def test_a_held_out_region_is_never_a_training_target_and_is_where_region_targets_lie():
    import numpy as np

    from reach_stack.targets import TargetConfig, outside_region_target, region_target
    from robots.catalogue import get_robot
    from robots.kinematics import Kinematics

    desc, cfg = get_robot("puma560"), TargetConfig()
    rng = np.random.default_rng(0)
    joint = desc.policy_joints[0]
    kin = Kinematics(desc)

    def first_offset_deg(target):  # the first policy joint's angle that reaches the target, from home
        q = kin.ik(target, joints=list(desc.policy_joints), tol_m=1e-4, restarts=0).q
        return np.degrees(q[joint] - desc.home[joint])

    outside = [first_offset_deg(outside_region_target(desc, cfg, rng)) for _ in range(20)]
    inside = [first_offset_deg(region_target(desc, cfg, rng)) for _ in range(20)]
    lo, hi = cfg.region_deg
    assert all(not lo - 0.5 < o < hi + 0.5 for o in outside)
    assert all(lo - 0.5 <= o <= hi + 0.5 for o in inside)
    with pytest.raises(ReachError, match="sub-interval"):
        TargetConfig(region_deg=(30.0, 60.0))
