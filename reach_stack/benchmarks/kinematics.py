"""`reach-stack bench kinematics`: FK, Jacobian and IK timings [µs] and the IK success rate.

For each catalogue robot: Pinocchio FK (end-effector position), DH-table FK in numpy (one
configuration, and per configuration in a batch), the frame Jacobian, and position IK on N random
reachable targets (all joints, and the policy joints alone), targets drawn from one seed.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from robots.catalogue import list_robots
from robots.description import RobotDescription
from robots.dh import dh_ee_position, dh_fk_batch
from robots.kinematics import Kinematics
from robots.user_robot import resolve_robot
from robots.workspace import sample_joint_configurations

US_PER_S = 1e6


def _per_call_us(fn: Callable[[np.ndarray], Any], inputs: np.ndarray) -> float:
    start = time.perf_counter()
    for x in inputs:
        fn(x)
    return (time.perf_counter() - start) / len(inputs) * US_PER_S


def _ik_stats(kin: Kinematics, q_true: np.ndarray, joints: tuple[int, ...] | None) -> dict[str, float]:
    targets = [kin.fk_position(q) for q in q_true]
    times, successes, iterations = [], 0, []
    for target in targets:
        start = time.perf_counter()
        res = kin.ik(target, joints=joints)
        times.append((time.perf_counter() - start) * US_PER_S)
        successes += res.success
        iterations.append(res.iterations)
    return {
        "success_rate": successes / len(targets),
        "mean_us": float(np.mean(times)),
        "median_us": float(np.median(times)),
        "p95_us": float(np.percentile(times, 95)),
        "mean_iterations": float(np.mean(iterations)),
    }


def _dh_fk_us(desc: RobotDescription, q_all: np.ndarray) -> dict[str, float | None]:
    """Per-call and per-configuration (batched) times of the numpy DH forward kinematics [us]; None for an arm
    without a DH table (a URDF arm)."""
    if desc.dh is None:
        return {"fk_dh_numpy_us": None, "fk_dh_numpy_batch_us_per_config": None}
    start = time.perf_counter()
    dh_fk_batch(desc, q_all)
    batch_us = (time.perf_counter() - start) / len(q_all) * US_PER_S
    return {"fk_dh_numpy_us": _per_call_us(lambda q: dh_ee_position(desc, q), q_all),
            "fk_dh_numpy_batch_us_per_config": batch_us}


def bench_robot(desc: RobotDescription, n: int, rng: np.random.Generator) -> dict[str, Any]:
    """All figures for one robot on `n` random configurations / targets (IK targets: Pinocchio's FK of them)."""
    kin = Kinematics(desc)
    q_all = sample_joint_configurations(desc, n, rng, joints=range(desc.n_joints))
    q_policy = sample_joint_configurations(desc, n, rng, joints=desc.policy_joints)
    return {
        "robot": desc.name,
        "n": n,
        "fk_pinocchio_us": _per_call_us(kin.fk_position, q_all),
        **_dh_fk_us(desc, q_all),
        "jacobian_pinocchio_us": _per_call_us(kin.jacobian, q_all),
        "ik_all_joints": _ik_stats(kin, q_all, None),
        "ik_policy_joints": _ik_stats(kin, q_policy, desc.policy_joints),
    }


def _text(results: list[dict[str, Any]]) -> str:
    lines = []
    for r in results:
        dh = ("DH numpy: no DH table" if r["fk_dh_numpy_us"] is None else
              f"DH numpy {r['fk_dh_numpy_us']:.1f} us (batch {r['fk_dh_numpy_batch_us_per_config']:.2f} us/config)")
        lines.append(f"{r['robot']} (n={r['n']}): FK pinocchio {r['fk_pinocchio_us']:.1f} us, {dh}, "
                     f"Jacobian {r['jacobian_pinocchio_us']:.1f} us")
        for key in ("ik_all_joints", "ik_policy_joints"):
            s = r[key]
            lines.append(f"  IK {key[3:]:<14} success {100 * s['success_rate']:.1f} %, "
                         f"mean {s['mean_us']:.0f} us, median {s['median_us']:.0f} us, "
                         f"p95 {s['p95_us']:.0f} us, "
                         f"{s['mean_iterations']:.1f} iterations")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark for the chosen robots and print the figures."""
    rng = np.random.default_rng(args.seed)
    results = [bench_robot(resolve_robot(name), args.n, rng) for name in args.robots]
    print(json.dumps(results, indent=2) if args.json else _text(results))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench kinematics`."""
    p = subparsers.add_parser("kinematics", help="FK/IK timings [us] and IK success rate",
                              description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=500, help="random configurations / IK targets per robot")
    p.add_argument("--seed", type=int, default=0, help="seed of the random targets")
    p.add_argument("--robots", nargs="+", default=list_robots(), metavar="ROBOT",
                   help="catalogue robot names or user robot configs .toml/.json "
                        f"(default: all of {', '.join(list_robots())})")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run)
