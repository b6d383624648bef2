"""`reach-stack average`: one policy file whose weights are the mean of several checkpoints of one run."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def run(args: argparse.Namespace) -> int:
    """Average the checkpoints' weights into `--out` (refused when it exists, unless --force)."""
    from policies.averaging import average_checkpoints, describe
    from policies.checkpoint import load_checkpoint, save_checkpoint
    from reach_stack.errors import ReachError

    out = Path(args.out)
    if out.exists() and not args.force:
        raise ReachError(f"{out} already exists; choose another --out, or pass --force to replace it")
    sources = [checkpoint_file(spec) for spec in args.checkpoints]
    averaged = average_checkpoints([load_checkpoint(path) for path in sources])
    save_checkpoint(out, averaged.weights, averaged.metadata)
    summary = {"out": str(out), "checkpoints": [str(p) for p in sources], "robot": averaged.metadata.robot,
               "env_steps": averaged.metadata.env_steps}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {out}: {describe(averaged.metadata)}, {averaged.metadata.robot}; "
              f"evaluate it with `reach-stack eval --policy {out} --robot {averaged.metadata.robot}`")
    return 0


def checkpoint_file(spec: str) -> Path:
    """A checkpoint file named directly. Raises ReachError for a folder (which of its files is meant?)."""
    from reach_stack.errors import ReachError

    path = Path(spec)
    if path.is_dir():
        raise ReachError(f"{path} is a folder; name the checkpoint files to average, e.g. "
                         f"{path / 'checkpoints' / 'best.pt'} {path / 'checkpoints' / 'latest.pt'}")
    return path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `average`."""
    parser = subparsers.add_parser(
        "average", help="average the weights of checkpoints of one run into one policy file",
        description="Checkpoint averaging: the mean of the checkpoints' weights, one policy file that eval, "
                    "deploy and demo load like any other. The checkpoints must share robot, action set, "
                    "network, link scale and observation (checkpoints of one run, e.g. its best.pt and latest.pt).")
    parser.add_argument("checkpoints", nargs="+", metavar="CHECKPOINT", help="two or more policy files")
    parser.add_argument("--out", required=True, help="the averaged policy file to write")
    parser.add_argument("--force", action="store_true", help="replace --out if it exists")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)
