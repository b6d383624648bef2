"""`reach-stack report`: gather results folders into a Markdown report, PNG figures and raw JSON.

Output folder layout:

    report.md                  tables (the paper's numbers beside ours), figures, regenerate commands
    figures/*.png              one per figure, the command that regenerates it written beside it
    results/<experiment>.json  manifest, summary and every job's result.json
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from reach_stack.experiments import get_experiment, list_experiments
from reach_stack.experiments.errors import ExperimentError, VersionMismatchError
from reach_stack.experiments.grid import Experiment, SweepOptions, is_finished, read_manifest, read_results

QUICK_BANNER = ("> **QUICK MODE** — these results come from `--quick` runs with tiny training budgets (a few "
                "hundred env steps). They prove the pipeline end to end; the DRL numbers are NOT results. The "
                "IK/FK, calibrated IK/FK and lattice numbers are exact computations and do hold.\n")

MIXED_BANNER = ("> **PART QUICK MODE** — sections whose job line says *quick* come from `--quick` runs with tiny "
                "training budgets: their DRL numbers are NOT results. Sections that say *full budget* are results.\n")


def find_results(results_dir: Path) -> list[Path]:
    """`results_dir` if it is one results folder, else its sub-folders that are, in the paper's order."""
    results_dir = Path(results_dir)
    if read_manifest(results_dir) is not None:
        return [results_dir]
    found = [p for p in sorted(results_dir.iterdir()) if p.is_dir() and read_manifest(p) is not None] \
        if results_dir.is_dir() else []
    order = {name: i for i, name in enumerate(list_experiments())}
    return sorted(found, key=lambda p: (order.get(read_manifest(p)["experiment"], len(order)), p.name))


def _check_versions(folders: list[Path]) -> str:
    """The one code version of all folders and their jobs; raises VersionMismatchError naming them."""
    versions: dict[str, list[str]] = {}
    for folder in folders:
        versions.setdefault(read_manifest(folder)["code_version"], []).append(str(folder))
        for payload in read_results(folder):
            versions.setdefault(payload["code_version"], []).append(f"{folder}/jobs/{payload['job']}")
    if len(versions) > 1:
        listing = "; ".join(f"{v}: {', '.join(sorted(set(where))[:3])}" for v, where in sorted(versions.items()))
        raise VersionMismatchError(f"results from different reach-stack versions cannot share a report ({listing}); "
                                   "rerun the older ones with `reach-stack experiment NAME --rerun`")
    return next(iter(versions))


def current_results(folder: Path, experiment: Experiment, manifest: dict[str, Any]
                    ) -> tuple[list[dict[str, Any]], list[str]]:
    """The folder's results of jobs that are finished now (this code version, parameters and settings:
    `grid.is_finished`), and the names of the results left out (made otherwise, or unverifiable)."""
    sweep = SweepOptions.from_dict(manifest["options"])
    current = {job.name for stage in experiment.stages(sweep) for job in stage if is_finished(folder, job)}
    payloads = read_results(folder)
    return ([p for p in payloads if p["job"] in current],
            sorted(p["job"] for p in payloads if p["job"] not in current))


def compute_note(payloads: list[dict[str, Any]]) -> str:
    """The compute the jobs took: CPU-minutes where result.json has the job's CPU time, else wall-clock
    minutes (for results without a recorded CPU time; inflated when other work shared the cores). Both
    count the process that finished a job: the part of an interrupted job before its resume is not in."""
    cpu = [p["cpu_s"] for p in payloads if "cpu_s" in p]
    wall_only = [p["wall_s"] for p in payloads if "cpu_s" not in p]
    parts = []
    if cpu:
        parts.append(f"{sum(cpu) / 60:.1f} CPU-minutes in total ({len(cpu)} jobs' process CPU time, from the "
                     "start or resume that finished each)")
    if wall_only:
        parts.append(f"{sum(wall_only) / 60:.1f} wall-clock minutes for {len(wall_only)} jobs without a CPU time "
                     "(older results; wall-clock counts the time other work shared the cores)")
    return "; ".join(parts) if parts else "no compute recorded"


def _left_out_note(left_out: list[str]) -> str:
    if not left_out:
        return ""
    return (f" {len(left_out)} older results are left out, made with other settings or without their run "
            f"folder to check them against (`{left_out[0]}`{', ...' if len(left_out) > 1 else ''}): the "
            "command below reruns them.")


def regenerate_command(manifest: dict[str, Any], folder: Path, results_dir: Path, out: Path) -> str:
    """The commands that rebuild this experiment's results and the report."""
    options = manifest["options"]
    parts = [f"reach-stack experiment {manifest['experiment']}"]
    robots = options["robots"]
    parts.append(f"--robot {robots[0]}" if len(robots) == 1 else "--robot all")
    parts.append(f"--seeds {options['seeds']}")
    if options.get("levels"):
        parts.append("--levels " + " ".join(f"{lv:g}" for lv in options["levels"]))
    if options.get("quick"):
        parts.append("--quick")
    parts.append(f"--out {folder}")
    return " ".join(p for p in parts if p) + f" && reach-stack report --results {results_dir} --out {out}"


def build_report(results_dir: Path, out: Path) -> Path:
    """Write report.md, figures and raw results JSON for every results folder found; returns report.md.

    Raises ExperimentError when no results folder is found, VersionMismatchError for mixed versions.
    """
    folders = find_results(results_dir)
    if not folders:
        raise ExperimentError(f"no experiment results under {results_dir} (no manifest.json): run "
                              "`reach-stack experiment NAME` first, or pass --results DIR")
    version = _check_versions(folders)
    out = Path(out)
    (out / "results").mkdir(parents=True, exist_ok=True)
    figures = out / "figures"
    quick_flags = [bool(read_manifest(f)["options"].get("quick")) for f in folders]
    quick = any(quick_flags)
    lines = ["# reach-stack: the paper's experiments", "",
             f"reach-stack {version}. Generated by `reach-stack report --results {results_dir} --out {out}`.", ""]
    if quick:
        lines += [QUICK_BANNER if all(quick_flags) else MIXED_BANNER, ""]
    names = [read_manifest(f)["experiment"] for f in folders]
    for folder in folders:
        manifest = read_manifest(folder)
        # two folders of one experiment (e.g. one per robot) keep apart: raw results named by folder
        raw = manifest["experiment"] if names.count(manifest["experiment"]) == 1 else folder.name
        experiment = get_experiment(manifest["experiment"])
        payloads, left_out = current_results(folder, experiment, manifest)
        summary = experiment.summarise(payloads)
        command = regenerate_command(manifest, folder, Path(results_dir), out)
        mode = "quick" if manifest["options"].get("quick") else "full budget"
        title = experiment.title if raw == experiment.name else f"{experiment.title} — `{folder.name}`"
        lines += [f"## {title}", "",
                  f"{len(payloads)} jobs ({mode}), {compute_note(payloads)}. Raw results: `results/{raw}.json`."
                  + _left_out_note(left_out), "",
                  experiment.render(summary, figures if raw == experiment.name else figures / raw, command), ""]
        (out / "results" / f"{raw}.json").write_text(
            json.dumps({"manifest": manifest, "summary": summary, "jobs": payloads}, indent=1))
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
