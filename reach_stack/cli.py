"""The `reach-stack` command line: sub-commands are discovered in `reach_stack.commands`.

Each module in `reach_stack/commands/` exposes `register(subparsers)`, which adds one
sub-command whose parser sets `func` (called with the parsed args, returns an exit code).
Errors derived from the packages' exception families are printed without a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import pkgutil
import sys
from collections.abc import Sequence

import reach_stack.commands as commands_pkg


def _user_errors() -> tuple[type[BaseException], ...]:
    """Exception families whose messages are meant for the user (no traceback)."""
    from hal.errors import HalError
    from robots.errors import RobotError

    families: list[type[BaseException]] = [RobotError, HalError]
    for module, name in (("policies.errors", "PolicyError"), ("reach_stack.errors", "ReachError"),
                         ("calibration.errors", "CalibrationError")):
        with contextlib.suppress(ImportError, AttributeError):
            families.append(getattr(importlib.import_module(module), name))
    return tuple(families)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser with every discovered sub-command; with `command` (the first word of a command
    line), that command's alone where the module of its name (dashes as underscores) registers it.

    Registering a command imports its module and what that imports (bench's benchmarks import torch, scipy
    and matplotlib), so a command line builds only its own command's parser: `reach-stack mock-arm` starts
    without them. A word that names no command gets every command (help, or argparse's choice error)."""
    parser = argparse.ArgumentParser(
        prog="reach-stack",
        description="Learn to reach from pixels in simulation; deploy to a simulated or CAN arm.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    names = sorted(info.name for info in pkgutil.iter_modules(commands_pkg.__path__))
    own = command.replace("-", "_") if command is not None else None
    for name in [own] if own in names else names:
        importlib.import_module(f"{commands_pkg.__name__}.{name}").register(sub)
    if own in names and command not in sub.choices:  # its module registers other names: every command
        return build_parser()
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `reach-stack` console script; returns the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except _user_errors() as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a path that cannot be read or written: say which and why, no traceback
        where = f" {exc.filename}" if exc.filename else ""
        print(f"error: cannot access{where}: {exc.strerror or exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
