"""Shared test fixtures. The hal.Arm contract suite's backend registry is in tests/contract/conftest.py."""

from __future__ import annotations

import pytest

from robots.catalogue import get_robot
from robots.description import RobotDescription


@pytest.fixture(scope="session", autouse=True)
def update_variant_cache(tmp_path_factory) -> None:
    """The agents' timed-trial cache (policies.update_variant) in this test run's folder, not the user's."""
    import os

    os.environ["REACH_STACK_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))


@pytest.fixture
def puma560() -> RobotDescription:
    """The Puma 560 description from the catalogue."""
    return get_robot("puma560")


@pytest.fixture(scope="session")
def quick_target() -> tuple[str, str, str]:
    """`--target X Y Z` for puma560 that the puma560 test policy (tests/policies) reaches in 4 coarse steps,
    in sim and on the mock CAN arms alike: the tool at home with the policy joints moved by (10, 5, 5) deg,
    14 cm away, on the 5-degree lattice (14.2, 12.1, 7.1, 5.6, 0.0 cm: no step but the last ends near the
    2 cm threshold). A mock CAN episode runs in real control periods (about 90 for each 5-degree step):
    deploys that check no behaviour of the policy's own fixed target go here."""
    from reach_stack.targets import TargetConfig, fixed_target

    target = fixed_target(get_robot("puma560"), TargetConfig(fixed_offset_deg=(10.0, 5.0, 5.0)), None)
    return tuple(str(float(v)) for v in target)


# -- tiny training runs (tests/test_train_*.py, test_eval_deploy_cli.py, test_hil_deploy.py) -------------
# A test that needs a policy that reaches uses a test policy (tests/policies/README.md).

TINY_AGENT = {"learning_starts": 50, "batch_size": 8, "replay_capacity": 2000, "epsilon_decay_steps": 200}
"""AgentConfig overrides that make a run of a few hundred steps learn (and update) at all."""
TINY_THREADS = 1
"""The torch threads of a tiny run (its `policies.runtime.RuntimeConfig`; the rest is chosen for this CPU)."""


def tiny_train_config(**changes):
    """A TrainConfig of 300 fixed-target steps: epochs of 50, evals (of one episode) every 150, checkpoints
    every 100. The fixed target's episodes all start at home, so a second evaluation episode would repeat the
    first."""
    from reach_stack.train import TrainConfig

    base = {"targets": "fixed", "steps": 300, "epoch_steps": 50, "eval_every_steps": 150, "eval_episodes": 1,
            "checkpoint_every_steps": 100, "heldout_episodes": 0}
    return TrainConfig(**{**base, **changes})


def train_tiny(out, **changes):
    """Train a tiny run into `out`; returns (TrainResult, measured wall time [s])."""
    import time

    import torch

    from policies.runtime import RuntimeConfig
    from reach_stack.train import Trainer

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    trainer = Trainer(tiny_train_config(**changes), out, agent_overrides=TINY_AGENT,
                      runtime=RuntimeConfig(threads=TINY_THREADS), progress=False)
    try:
        result = trainer.run_training()
    finally:
        trainer.close()
    return result, time.perf_counter() - t0


class TinyTraining:
    """The tiny-run helpers as a fixture (tests import no module from tests/)."""

    agent = TINY_AGENT
    config = staticmethod(tiny_train_config)

    @property
    def runtime(self):
        """The RuntimeConfig of a tiny run."""
        from policies.runtime import RuntimeConfig

        return RuntimeConfig(threads=TINY_THREADS)

    train = staticmethod(train_tiny)


@pytest.fixture(scope="session")
def tiny_training() -> TinyTraining:
    """`tiny_training.config(**changes)`, `.train(out, **changes)`, `.agent` (AgentConfig overrides),
    `.runtime` (its RuntimeConfig)."""
    return TinyTraining()


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """(run folder, TrainResult, measured wall [s]) of one tiny puma560 fixed-target run (seed 0), shared by the
    session: a test that resumes or alters the run works on a copy of its folder (shutil.copytree)."""
    out = tmp_path_factory.mktemp("tiny") / "run"
    result, wall_s = train_tiny(out)
    return out, result, wall_s


def _wait_until(predicate, timeout_s: float = 2.0) -> bool:
    """True as soon as `predicate()` holds (polled every 5 ms), else its value after `timeout_s` [s]."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


@pytest.fixture
def wait_until():
    """`wait_until(predicate, timeout_s=2.0) -> bool`: poll `predicate` until it holds or `timeout_s` [s] passes."""
    return _wait_until
