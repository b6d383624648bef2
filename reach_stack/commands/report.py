"""`reach-stack report`: the experiments' results folders as a Markdown report with figures and JSON."""

from __future__ import annotations

import argparse
from pathlib import Path

from reach_stack.commands.experiment import DEFAULT_OUT


def run(args: argparse.Namespace) -> int:
    """Build the report and print where it is."""
    from reach_stack.experiments.report import build_report

    path = build_report(Path(args.results), Path(args.out))
    print(f"report: {path}  (figures in {path.parent / 'figures'}, raw results in {path.parent / 'results'})")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `report`."""
    parser = subparsers.add_parser(
        "report", help="gather experiment results into a Markdown report (tables, PNG figures, JSON)",
        description="Read every results folder under --results (or one results folder) and write report.md, "
                    "figures/ and results/ to --out. Results of different code versions are refused.")
    parser.add_argument("--results", default=str(DEFAULT_OUT), help=f"results folder(s) (default {DEFAULT_OUT})")
    parser.add_argument("--out", default="docs/results", help="report folder (default docs/results)")
    parser.set_defaults(func=run)
