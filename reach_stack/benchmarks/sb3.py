"""`reach-stack bench sb3`: Stable-Baselines3's DQN (CnnPolicy) on the same env and goal, for comparison.

SB3 is an optional extra (`pip install -e '.[compare]'`). Its DQN gets the same env (kinematic
sim, same action set and reward), the same core hyper-parameters as our `fast` preset where SB3
has them (gamma, lr, batch, train_freq, learning_starts, target update, epsilon schedule) and the
same stopping rule: greedy evaluation on the same evaluation seeds every `eval_every` steps,
stop when the success goal is met. Reported: training wall-clock to the goal (evaluation time
excluded), steps to the goal, env steps/s.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

from reach_stack.benchmarks.train import TASKS
from reach_stack.cli_args import nonneg_int, positive_int
from reach_stack.errors import ReachError


def run(args: argparse.Namespace) -> int:
    """Train SB3 DQN until the task's goal or the budget; print the figures."""
    try:
        from stable_baselines3 import DQN
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError:
        raise ReachError("stable-baselines3 is not installed: pip install -e '.[compare]'") from None
    import torch

    from policies.presets import get_preset
    from reach_stack.evaluate import evaluate
    from reach_stack.seeds import Purpose
    from reach_stack.train import TrainConfig, make_env
    from robots.user_robot import robot_spec

    torch.set_num_threads(args.threads or _our_threads())
    # exploration presses against the joint limits all the time; the trainer silences these clamps too
    logging.getLogger("hal.arm").setLevel(logging.ERROR)
    task = TASKS[args.task]
    cfg = TrainConfig(robot=robot_spec(args.robot), targets=task["targets"], seed=args.seed)
    env, eval_env = make_env(cfg), make_env(cfg)
    fast = get_preset("fast")
    budget = args.steps or task["steps"]

    class StopAtSuccess(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.eval_s, self.reached_at, self.last = 0.0, None, None

        def _on_step(self) -> bool:
            if self.num_timesteps % task["eval_every"]:
                return True
            t0 = time.perf_counter()
            policy = lambda obs: int(self.model.predict(obs, deterministic=True)[0])  # noqa: E731
            result = evaluate(policy, eval_env, task["eval_episodes"], seed=cfg.stream(Purpose.TRAIN_EVAL))
            self.eval_s += time.perf_counter() - t0
            self.last = result.summary()
            print(f"sb3 step {self.num_timesteps}: eval success {self.last['success_rate']:.0%}", flush=True)
            if result.success_rate >= task["goal"]:
                self.reached_at = self.num_timesteps
                return False
            return True

    model = DQN(
        "CnnPolicy", env, learning_rate=fast.lr, buffer_size=min(fast.replay_capacity, 100_000),
        learning_starts=fast.learning_starts, batch_size=fast.batch_size, gamma=fast.gamma,
        train_freq=fast.train_freq, gradient_steps=fast.gradient_steps,
        target_update_interval=fast.target_update_interval * fast.train_freq,
        exploration_fraction=fast.epsilon_decay_steps / budget, exploration_initial_eps=fast.epsilon_start,
        exploration_final_eps=fast.epsilon_end, optimize_memory_usage=False, seed=args.seed, verbose=0,
        device="cpu",
    )
    callback = StopAtSuccess()
    t0 = time.perf_counter()
    model.learn(total_timesteps=budget, callback=callback)
    wall = time.perf_counter() - t0
    steps = model.num_timesteps
    summary = {"library": "stable-baselines3 DQN CnnPolicy", "task": args.task, "robot": args.robot,
               "seed": args.seed, "reached_goal": callback.reached_at is not None,
               "steps_to_goal": callback.reached_at, "train_wall_s_to_goal": round(wall - callback.eval_s, 1),
               "steps_per_s": round(steps / max(wall - callback.eval_s, 1e-9), 1), "last_eval": callback.last}
    print(json.dumps(summary) if args.json else "\n".join(f"{k}: {v}" for k, v in summary.items()))
    env.close()
    eval_env.close()
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench sb3`."""
    parser = subparsers.add_parser("sb3", help="Stable-Baselines3 DQN on the same task (needs the compare extra)")
    parser.add_argument("--task", choices=sorted(TASKS), default="fixed")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default: puma560)")
    parser.add_argument("--seed", type=nonneg_int, default=0)
    parser.add_argument("--steps", type=positive_int, default=None, help="step budget (default: the task's)")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch threads (default: the count our agent chooses for this CPU)")
    parser.add_argument("--json", action="store_true")
    parser.set_defaults(func=run)


def _our_threads() -> int:
    """The torch threads our agent chooses on this CPU for the fast preset's DRL1 updates (so both use the same)."""
    from policies.presets import get_preset
    from policies.update_variant import VariantRequest, choose_update_tuning

    preset = get_preset("fast")
    request = VariantRequest(network=preset.network, n_actions=6, batch_size=preset.batch_size)
    return choose_update_tuning(request).variant.threads
