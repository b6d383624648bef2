"""`reach-stack bench views`: how precisely a CNN reads the tool-to-target offset from the wide view, the zoomed
view, and both.

The measurement behind the zoomed view (`reach_stack.target_window`, `train --zoom`): the stop is worth
taking only within the success threshold, so a policy must tell 1 cm from 3 cm in its pixels. For `--frames`
scenes per robot (the policy joints offset from home over the target region's span, the target ball placed up
to 10 cm from the tool point in a random direction, denser near it), one 84x84 frame of the camera and its
window magnified `--zoom` times, found by the ball's colour in that frame, are rendered; scenes where the
window is not found are skipped. A CNN (the drl1 network of `policies.networks` with 3 outputs) is fitted to
the offset [m] on 80 % of the scenes for `--epochs` epochs and judged on the other 20 %, once per input: the
wide frame, the window, and both as two channels. Reported per input: the offset error's median and p90 [cm],
its median within 4 cm of the target, the error of the distance, and how often "within 2 cm" is told right.
Scenes and fits come from `--seed` (default 2100); torch runs on one thread, so the figures do not depend on
the CPU's core count.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from policies.networks import get_network
from policies.observation import ObservationSpec, preprocess_frame
from reach_stack.env import ReachEnv
from reach_stack.scene_objects import rig_looks
from reach_stack.target_window import target_window, window_detector
from reach_stack.targets import TargetConfig
from robots.user_robot import resolve_robot

INPUTS = ("wide", "zoom", "wide+zoom")
OFFSET_SCALE = 20.0  # the fit reads offsets in units of 5 cm
MAX_OFFSET_M = 0.10


def render_scenes(robot: str, rig: str, zoom: float, n_frames: int, seed: int, progress: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(wide frames, windows, offsets [m]) of `n_frames` scenes: uint8 (N, 84, 84) twice and float32 (N, 3)."""
    env = ReachEnv(robot=resolve_robot(robot), rig=rig, terminate_on_success=False, zoom=zoom, action_set="fine+stop")
    rng = np.random.default_rng(seed)
    spec = ObservationSpec(frames=1)
    detector = window_detector(rig_looks(rig))
    desc = env.description
    span = np.radians(np.asarray(TargetConfig().span_deg))
    wide, zoomed, offsets = [], [], []
    try:
        env.reset(seed=seed)
        camera, world = env.arm.camera, env.world
        with tqdm(total=n_frames, disable=None if progress else True, unit="scene") as bar:
            while len(offsets) < n_frames:
                q = desc.home.copy()
                q[list(desc.policy_joints)] += rng.uniform(-span, span)
                world.reset_pose(q)
                tool = world.true_ee_position()
                direction = rng.normal(size=3)
                target = tool + MAX_OFFSET_M * rng.random() ** 1.5 * direction / np.linalg.norm(direction)
                if target[2] < 0.08:
                    continue
                world.place_target(target)
                frame = camera.read().image
                window = target_window(frame, detector, zoom)
                if window is None:
                    continue
                _, window_image = camera.read_window(window)
                wide.append(preprocess_frame(frame, spec))
                zoomed.append(preprocess_frame(window_image, spec))
                offsets.append(target - tool)
                bar.update()
    finally:
        env.close()
    return np.array(wide), np.array(zoomed), np.array(offsets, dtype=np.float32)


def fit_offsets(pixels: np.ndarray, offsets: np.ndarray, epochs: int, seed: int) -> dict[str, float]:
    """Fit a CNN to `offsets` from `pixels` (N, C, 84, 84) on the first 80 %; the errors on the rest [cm]."""
    torch.manual_seed(seed)
    x = torch.from_numpy(np.ascontiguousarray(pixels))  # uint8: the network scales it by 1/255
    y = torch.from_numpy(offsets) * OFFSET_SCALE
    n_fit = int(0.8 * len(x))
    model = get_network("drl1", 3, ObservationSpec(frames=int(x.shape[1])))
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-4)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        order = torch.randperm(n_fit, generator=generator)
        for start in range(0, n_fit, 64):
            rows = order[start:start + 64]
            loss = nn.functional.smooth_l1_loss(model(x[rows]), y[rows])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        predicted = (model(x[n_fit:]) / OFFSET_SCALE).numpy()
    truth = offsets[n_fit:]
    error_cm = 100.0 * np.linalg.norm(predicted - truth, axis=1)
    distance_cm, predicted_cm = 100.0 * np.linalg.norm(truth, axis=1), 100.0 * np.linalg.norm(predicted, axis=1)
    near = distance_cm < 4.0
    return {"offset_error_cm_median": float(np.median(error_cm)),
            "offset_error_cm_p90": float(np.percentile(error_cm, 90)),
            "offset_error_cm_median_within_4cm": float(np.median(error_cm[near])) if near.any() else float("nan"),
            "distance_error_cm_median": float(np.median(np.abs(predicted_cm - distance_cm))),
            "within_2cm_told_right": float(np.mean((predicted_cm < 2.0) == (distance_cm < 2.0))),
            "judged": int(len(truth))}


def bench_views(robot: str, rig: str, zoom: float, n_frames: int, epochs: int, seed: int,
                progress: bool = True) -> dict[str, Any]:
    """The figures of one robot (module docstring)."""
    torch.set_num_threads(1)
    start = time.perf_counter()
    wide, zoomed, offsets = render_scenes(robot, rig, zoom, n_frames, seed, progress)
    pixels = {"wide": wide[:, None], "zoom": zoomed[:, None], "wide+zoom": np.stack([wide, zoomed], axis=1)}
    fits = {name: fit_offsets(pixels[name], offsets, epochs, seed) for name in INPUTS}
    return {"robot": robot, "rig": rig, "zoom": zoom, "frames": n_frames, "epochs": epochs, "seed": seed,
            "fits": fits, "wall_s": round(time.perf_counter() - start, 1)}


def _text(r: dict[str, Any]) -> str:
    lines = [f"{r['robot']} ({r['rig']}, zoom {r['zoom']:g}, {r['frames']} scenes, {r['epochs']} epochs, "
             f"seed {r['seed']}, {r['wall_s']:.0f} s)"]
    for name, fit in r["fits"].items():
        lines.append(f"  {name:9s}: offset error median {fit['offset_error_cm_median']:.2f} cm (p90 "
                     f"{fit['offset_error_cm_p90']:.2f}), within 4 cm {fit['offset_error_cm_median_within_4cm']:.2f} "
                     f"cm; distance error median {fit['distance_error_cm_median']:.2f} cm; within 2 cm told right "
                     f"{100 * fit['within_2cm_told_right']:.1f} % of {fit['judged']}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark for each robot and print the figures."""
    results = [bench_views(name, args.rig, args.zoom, args.frames, args.epochs, args.seed, progress=not args.json)
               for name in args.robots]
    print(json.dumps(results) if args.json else "\n".join(_text(r) for r in results))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench views`."""
    from reach_stack.cli_args import magnification, positive_int
    from reach_stack.scene_objects import RIGS

    p = subparsers.add_parser("views", help="how precisely a CNN reads the tool-to-target offset from the wide and "
                                            "the zoomed view", description=__doc__.splitlines()[0])
    p.add_argument("--rig", default="stand-v1", choices=sorted(RIGS), help="the rig drawn (default stand-v1)")
    p.add_argument("--robots", nargs="+", default=["puma560"], metavar="ROBOT",
                   help="catalogue robot names or user robot configs .toml/.json (default puma560)")
    p.add_argument("--zoom", type=magnification, default=4.0, help="the window's magnification (default 4)")
    p.add_argument("--frames", type=positive_int, default=4000, help="scenes per robot (default 4000)")
    p.add_argument("--epochs", type=positive_int, default=25, help="epochs of each fit (default 25)")
    p.add_argument("--seed", type=int, default=2100, help="seed of scenes and fits (default 2100)")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run)
