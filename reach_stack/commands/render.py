"""`reach-stack render`: save what the camera sees, so a user can check the scene at a glance."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from policies.observation import preprocess_frame
from reach_stack.cli_args import nonneg_int


def run(args: argparse.Namespace) -> int:
    """Write one PNG: the 84x84 policy input (enlarged) beside a larger colour view."""
    import gymnasium

    from reach_stack import ENV_ID

    env = gymnasium.make(ENV_ID, robot=args.robot, targets=args.targets, render_mode="rgb_array")
    env.reset(seed=args.seed)
    big = env.render()
    small = env.unwrapped.arm.camera.read().image
    gray = preprocess_frame(small)
    env.close()
    size = big.shape[0]
    gray_big = cv2.resize(gray, (size, size), interpolation=cv2.INTER_NEAREST)
    picture = np.concatenate([np.repeat(gray_big[:, :, None], 3, axis=2), big], axis=1)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {out}: check the folder exists and the extension is .png/.jpg")
    print(f"wrote {out}: left the 84x84 grayscale policy input (enlarged), right a {size}px colour view")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `render`."""
    parser = subparsers.add_parser("render", help="save a picture of the camera view of the default scene")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default: puma560)")
    parser.add_argument("--targets", default="random", help="target mode for the shown target")
    parser.add_argument("--seed", type=nonneg_int, default=0)
    parser.add_argument("-o", "--output", default="view.png", help="PNG file to write (default view.png)")
    parser.set_defaults(func=run)
