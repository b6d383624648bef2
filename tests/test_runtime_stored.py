"""Run folders, training states and experiment results that keep the runtime settings (num_threads,
bf16_autocast, channels_last) inside the agent's config still load, resume and stay current."""

from __future__ import annotations

import json
import shutil

import numpy as np
import torch

from policies.agent import DQNAgent
from policies.observation import Observation
from policies.presets import AgentConfig
from policies.runtime import RuntimeConfig
from reach_stack.experiments.budgets import TrainBudget, quick_budget, stored_params
from reach_stack.experiments.grid import as_json
from reach_stack.experiments.training import stored_definition
from reach_stack.train import Trainer

OLD_AGENT_RUNTIME = {"num_threads": 1, "bf16_autocast": False, "channels_last": False}


def _as_older_folder(run_dir) -> None:
    """Rewrite a run folder's config.json with the runtime settings inside "agent" and no "runtime" section."""
    path = run_dir / "config.json"
    config = json.loads(path.read_text())
    del config["runtime"]
    config["agent"].update(OLD_AGENT_RUNTIME)
    path.write_text(json.dumps(config))


def test_an_older_run_folder_resumes_with_the_runtime_its_agent_section_held(tiny_run, tiny_training, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_run[0], out)  # a finished default tiny run (300 steps), rewritten as an older one
    definition = stored_definition(out)
    _as_older_folder(out)
    assert stored_definition(out) == definition  # the runtime settings never were part of what is learned
    trainer = Trainer(tiny_training.config(steps=350), out, resume=True, progress=False)
    try:
        assert trainer.runtime == RuntimeConfig(threads=1, precision="fp32", memory_format="nchw")
        assert trainer.agent.tuning.source == "given" and trainer.agent.env_steps == 300
        trainer.run_training()
    finally:
        trainer.close()
        torch.set_num_threads(1)
    config = json.loads((out / "config.json").read_text())
    assert set(OLD_AGENT_RUNTIME) & set(config["agent"]) == set()  # written back in this version's layout
    assert config["runtime"]["requested"] == {"threads": 1, "precision": "fp32", "memory_format": "nchw"}
    assert stored_definition(out)["agent"] == definition["agent"]


def test_a_training_state_whose_agent_config_holds_runtime_fields_loads():
    config = AgentConfig(replay_capacity=300, learning_starts=16, batch_size=8)
    runtime = RuntimeConfig(threads=1, precision="fp32")
    agent = DQNAgent(config, 4, seed=0, runtime=runtime)
    rng = np.random.default_rng(0)
    obs = Observation(rng.integers(0, 256, (4, 84, 84), dtype=np.uint8))
    agent.act(obs, 0)
    state = agent.training_state()
    state["config"] = {**state["config"], **OLD_AGENT_RUNTIME}
    resumed = DQNAgent(config, 4, seed=1, runtime=runtime)
    resumed.load_training_state(state)
    assert all(torch.equal(a, b) for a, b in zip(agent.online.state_dict().values(),
                                                 resumed.online.state_dict().values(), strict=True))


def test_a_stored_job_with_the_agents_num_threads_is_current():
    budget = quick_budget(150)
    stored = {**budget.to_dict(), "agent": {**budget.to_dict()["agent"], "num_threads": 1}}
    del stored["runtime"]
    params = {"robot": "puma560", "seed": 0, "budget": stored}
    assert as_json(stored_params(params)) == as_json({**params, "budget": budget.to_dict()})
    assert TrainBudget.from_dict(stored) == budget and budget.runtime == RuntimeConfig(threads=1)
    other = {**stored, "agent": {**stored["agent"], "num_threads": 2}}
    assert as_json(stored_params({**params, "budget": other})) != as_json({**params, "budget": budget.to_dict()})
