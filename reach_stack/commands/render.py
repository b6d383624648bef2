"""`reach-stack render`: save what the camera sees, so a user can check the scene at a glance; with
`--randomise NAME`, a grid of randomised episodes' first frames (what a policy trained under it sees); with
`--zoom X`, the zoomed view around the target beside it (what a policy trained with `train --zoom X` sees)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from policies.observation import Observation
from reach_stack.cli_args import magnification, nonneg_int, positive_int
from reach_stack.scene_objects import DEFAULT_RIG, RIGS

if TYPE_CHECKING:
    from reach_stack.env import ReachEnv

CELL_PX = 160  # side of each view in a randomised grid
GRID_COLUMNS = 2  # episodes per row of the grid (each: policy input, colour view)


def run(args: argparse.Namespace) -> int:
    """Write one PNG: the 84x84 policy input (enlarged) beside a larger colour view, for one episode, or for
    `--episodes` randomised ones in a grid."""
    import gymnasium
    from tqdm import tqdm

    from reach_stack import ENV_ID
    from reach_stack.randomisation import get_randomisation

    randomisation = get_randomisation(args.randomise or "none")
    episodes = args.episodes if args.randomise else 1
    env = gymnasium.make(ENV_ID, robot=args.robot, targets=args.targets, rig=args.rig, randomisation=randomisation,
                         zoom=args.zoom, render_mode="rgb_array")
    size = CELL_PX if args.randomise else None
    try:
        cells = []
        for i in tqdm(range(episodes), desc="render", unit="episode", disable=None if episodes > 1 else True):
            obs, _ = env.reset(seed=args.seed + i)
            cells.append(_cell(env.unwrapped, Observation.from_gym(obs), size))
    finally:
        env.close()
    picture = cells[0] if len(cells) == 1 else _grid(cells, GRID_COLUMNS)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {out}: check the folder exists and the extension is .png/.jpg")
    if args.randomise:
        print(f"wrote {out}: {episodes} episodes randomised by {args.randomise} (seeds {args.seed}.."
              f"{args.seed + episodes - 1}), each the 84x84 grayscale policy input (enlarged) beside a colour view")
    else:
        zoomed = "" if args.zoom is None else f", then its {args.zoom:g}x window around the target"
        print(f"wrote {out}: left the 84x84 grayscale policy input (enlarged){zoomed}, right a "
              f"{picture.shape[0]}px colour view")
    return 0


def _cell(env: ReachEnv, obs: Observation, size_px: int | None) -> np.ndarray:
    """The newest step of the policy input `obs` (each view grayscale, enlarged) beside the env's colour view,
    `size_px` square each (None: the env's render size)."""
    big = env.render() if size_px is None else env.world.record(size_px, size_px)
    side = big.shape[0]
    views = obs.pixels[-env.observation_spec.views:]
    enlarged = [np.repeat(cv2.resize(v, (side, side), interpolation=cv2.INTER_NEAREST)[:, :, None], 3, axis=2)
                for v in views]
    return np.concatenate([*enlarged, big], axis=1)


def _grid(cells: list[np.ndarray], columns: int) -> np.ndarray:
    """`cells` (equal shapes) in rows of `columns`, the last row padded with white."""
    blank = np.full_like(cells[0], 255)
    rows = [cells[i:i + columns] for i in range(0, len(cells), columns)]
    rows[-1] = rows[-1] + [blank] * (columns - len(rows[-1]))
    return np.concatenate([np.concatenate(row, axis=1) for row in rows], axis=0)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `render`."""
    parser = subparsers.add_parser("render", help="save a picture of the camera view of the default scene")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default: puma560)")
    parser.add_argument("--targets", default="random", help="target mode for the shown target")
    parser.add_argument("--rig", default=DEFAULT_RIG, choices=sorted(RIGS),
                        help=f"the rig drawn: target ball, what holds it, tool marker (default {DEFAULT_RIG}; "
                             "stand-v1, the shipped policies', is one a user can build; docs/rig.md)")
    parser.add_argument("--randomise", default=None, metavar="NAME",
                        help="show episodes under this domain randomisation (robust-v1, as `train --randomise`): a "
                             "grid of --episodes first frames, seeds --seed, --seed + 1, ...")
    parser.add_argument("--episodes", type=positive_int, default=8,
                        help="episodes in the --randomise grid (default 8)")
    parser.add_argument("--zoom", type=magnification, default=None, metavar="X",
                        help="also the zoomed view: the window around the target magnified X times (train --zoom)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="episode seed (the first, with --randomise)")
    parser.add_argument("-o", "--output", default="view.png", help="PNG file to write (default view.png)")
    parser.set_defaults(func=run)
