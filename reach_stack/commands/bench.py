"""`reach-stack bench NAME`: speed and resource benchmarks (discovered in reach_stack.benchmarks)."""

from __future__ import annotations

import argparse
import importlib
import pkgutil

import reach_stack.benchmarks as benchmarks_pkg


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench` with one sub-command per module of reach_stack.benchmarks."""
    parser = subparsers.add_parser(
        "bench", help="measure speed (env steps/s, kinematics, CAN loop, training)",
        description="Benchmarks print their figures; add --json for machine-readable output.",
    )
    sub = parser.add_subparsers(dest="bench", metavar="NAME")
    for info in sorted(pkgutil.iter_modules(benchmarks_pkg.__path__), key=lambda m: m.name):
        importlib.import_module(f"{benchmarks_pkg.__name__}.{info.name}").register(sub)
    parser.set_defaults(func=lambda args: parser.print_help() or 2)
