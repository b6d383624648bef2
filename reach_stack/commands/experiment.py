"""`reach-stack experiment NAME`: run one of the paper's experiments as a sweep of jobs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from reach_stack.cli_args import positive_int
from reach_stack.experiments import list_experiments

DEFAULT_OUT = Path("runs/experiments")


def default_out(name: str, quick: bool) -> Path:
    """runs/experiments/NAME (NAME-quick for --quick: quick and full results never share a folder)."""
    return DEFAULT_OUT / (f"{name}-quick" if quick else name)


def run(args: argparse.Namespace) -> int:
    """Run the sweep, print one line per job, then the experiment's summary; 1 when a job failed."""
    from reach_stack.experiments import get_experiment
    from reach_stack.experiments.grid import SweepOptions
    from reach_stack.experiments.runner import RunnerConfig
    from reach_stack.experiments.sweep import resolve_robots, run_experiment

    experiment = get_experiment(args.name)
    seeds = args.seeds or (1 if args.quick else 3)
    options = SweepOptions(robots=resolve_robots(args.robot, experiment.default_robots), seeds=seeds,
                           quick=args.quick, levels=tuple(args.levels) if args.levels else None)
    runner = RunnerConfig(backend="ray" if (args.ray or args.ray_address) else "local", workers=args.jobs,
                          ray_address=args.ray_address)
    out = Path(args.out) if args.out else default_out(args.name, args.quick)

    def progress(outcome) -> None:
        if not args.json:
            extra = f"  {outcome.error}" if outcome.error else ""
            print(f"[{outcome.status:7s}] {outcome.name} ({outcome.wall_s:.1f} s){extra}", file=sys.stderr)

    outcomes = run_experiment(args.name, options, out, runner, rerun=args.rerun, on_done=progress)
    payloads = [o.payload for o in outcomes if o.payload is not None]
    summary = experiment.summarise(payloads)
    failed = [o.name for o in outcomes if o.status == "failed"]
    counts = {s: sum(o.status == s for o in outcomes) for s in ("done", "skipped", "failed")}
    if args.json:
        print(json.dumps({"experiment": args.name, "out": str(out), "jobs": counts, "failed": failed,
                          "summary": summary}, default=str))
    else:
        print(f"{args.name}: {counts['done']} done, {counts['skipped']} skipped, {counts['failed']} failed; "
              f"results in {out}")
        print(f"  report: reach-stack report --results {out.parent}")
        if failed:
            print(f"  failed jobs (see their error.txt): {', '.join(failed)}")
    return 1 if failed else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `experiment`."""
    parser = subparsers.add_parser(
        "experiment", help="run one of the paper's experiments (a sweep of jobs, one run folder each)",
        description="Run a grid of (robot, level, seed, ...) jobs in parallel processes (or on Ray). "
                    "Each job writes its own run folder; a restarted sweep skips the finished jobs.")
    parser.add_argument("name", choices=list_experiments(), help="which experiment")
    parser.add_argument("--robot", default=None,
                        help="catalogue robot name, 'all', or a user robot config .toml/.json (default: the "
                             "experiment's, e.g. both catalogue arms); jobs and tables are named by the arm's name")
    parser.add_argument("--seeds", type=positive_int, default=None, help="seeds per cell (default 3; 1 with --quick)")
    parser.add_argument("--levels", type=float, nargs="+", default=None, metavar="SCALE",
                        help="link-scale levels (sensitivity, sim-to-real, transfer), e.g. --levels 1.1 1.2")
    parser.add_argument("--quick", action="store_true",
                        help="tiny budgets: proves the pipeline in minutes; DRL numbers are not results")
    parser.add_argument("--jobs", type=positive_int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument("--out", default=None, help="results folder (default runs/experiments/NAME[-quick])")
    parser.add_argument("--rerun", action="store_true",
                        help="clear the results folder's jobs and run them all again (e.g. after a code change)")
    parser.add_argument("--ray", action="store_true", help="run the jobs as Ray tasks (ray.init local)")
    parser.add_argument("--ray-address", default=None, metavar="ADDR", help="Ray cluster address (implies --ray)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    parser.set_defaults(func=run)
