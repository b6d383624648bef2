"""Markdown tables and PNG figures of the experiments' summaries (matplotlib, Agg backend)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

from reach_stack.train import TrainConfig

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def mean_std(values: Sequence[float]) -> dict[str, float | int]:
    """{"mean", "std" (population; 0 for one value), "n"} of `values`."""
    a = np.asarray(values, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std()), "n": int(a.size)}


def fmt(stat: dict[str, Any] | float | None, digits: int = 2, show_n: bool = False) -> str:
    """'m ± s' of a mean_std dict (just 'm' for one value; ' (n=k)' added with show_n), a plain
    number, or '-' for None."""
    if stat is None:
        return "-"
    if isinstance(stat, dict):
        text = f"{stat['mean']:.{digits}f}" + (f" ± {stat['std']:.{digits}f}" if stat["n"] > 1 else "")
        return text + (f" (n={stat['n']})" if show_n else "")
    return f"{stat:.{digits}f}"


def seeds_note(counts: set[int]) -> tuple[str, bool]:
    """How many seeds the DRL cells hold, and whether the cells must say it (counts differ)."""
    if not counts:
        return "no DRL cells yet", False
    if len(counts) == 1:
        n = next(iter(counts))
        return f"{n} seed{'s' if n != 1 else ''} per cell", False
    return "seeds per cell differ (a sweep still running or partly done): each cell says its n", True


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def figure_block(path: Path, caption: str, command: str) -> str:
    """A figure in Markdown with the command that regenerates it written beside it.

    `path` lies in the report's `figures/` folder or in one sub-folder of it (one per results folder).
    """
    link = path.name if path.parent.name == "figures" else f"{path.parent.name}/{path.name}"
    return f"![{caption}](figures/{link})\n\n*{caption}.* Regenerate: `{command}`\n"


def save_figure(fig: Any, path: Path) -> Path:
    """Write `fig` as a PNG at `path` (its folder made) and close it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.set_layout_engine("tight")  # laid out in savefig's draw: fig.tight_layout() would draw it once more
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# -- sensitivity -----------------------------------------------------------------------------------

def sensitivity_section(summary: dict[str, Any], figures: Path, command: str) -> str:
    """Per robot: ours beside the paper's Table 2, the lattice floors, DRL per reward x action set."""
    parts = []
    robots = sorted({row["robot"] for row in summary["rows"]})
    for robot in robots:
        rows = [r for r in summary["rows"] if r["robot"] == robot]
        variants = sorted({key for r in rows for key in r["drl"]})
        seeds, show_n = seeds_note({r["drl"][v]["n"] for r in rows for v in r["drl"]})
        header = ["link scale", "IK/FK (cm)", "paper IK/FK", "calibrated IK/FK", "identified scale",
                  "floor paper set", "floor fine set", "DP optimum paper set: distance / sign reward",
                  *[f"DRL {v}" for v in variants], "paper DRL"]
        body = []
        for r in rows:
            paper = r.get("paper_cm") or {}
            dp = r.get("dp_final_paper_set_cm") or {}
            body.append([f"{r['level']:.2f}", fmt(r.get("ik_fk_cm")), fmt(paper.get("ik_fk")),
                         fmt(r.get("calibrated_ik_fk_cm"), 3), fmt(r.get("identified_scale"), 4),
                         fmt(r.get("floor_paper_cm")), fmt(r.get("floor_fine_cm")),
                         f"{fmt(dp.get('distance'))} / {fmt(dp.get('paper'))}",
                         *[fmt(r["drl"].get(v), show_n=show_n) for v in variants], fmt(paper.get("drl"))])
        path = _plot_sensitivity(rows, variants, figures / f"sensitivity_{robot}.png", robot)
        notes = "".join(f" {note}" for note in summary.get("notes", []))
        parts.append(f"### {robot}\n\nFinal Euclidean error in cm (DRL: mean ± std over seeds, {seeds}; "
                     f"variants are reward/action set).{notes}\n\n" + markdown_table(header, body) + "\n\n"
                     + sensitivity_goals(rows) + "\n"
                     + figure_block(path, f"Final error vs link scale, {robot}", command))
    return "\n".join(parts)


GOAL_MARGIN_CM = 0.5  # the goals: DRL within 0.5 cm of the paper set's floor, or of 0 with the fine set
CALIBRATED_GOAL_CM = 0.2


def sensitivity_goals(rows: list[dict[str, Any]]) -> str:
    """The issue's goals for one robot, each marked met or not met from the numbers, with the levels that
    miss and, for the fine set, the levels where the set's own floor already exceeds the goal."""
    def mark(ok: bool) -> str:
        return "met" if ok else "NOT met"

    ik = [r["ik_fk_cm"] for r in rows if r.get("ik_fk_cm") is not None]
    calibrated = [r["calibrated_ik_fk_cm"]["mean"] for r in rows if r.get("calibrated_ik_fk_cm")]
    lines = [f"- IK/FK error grows with the scale: {mark(all(b > a for a, b in zip(ik, ik[1:], strict=False)))}",
             f"- calibrated IK/FK <= {CALIBRATED_GOAL_CM} cm: {mark(all(c <= CALIBRATED_GOAL_CM for c in calibrated))}"]
    for variant in sorted({key for r in rows for key in r["drl"]}):
        fine = variant.split("/")[1] != "paper"

        def bound(r: dict[str, Any], fine: bool = fine) -> float:
            return GOAL_MARGIN_CM if fine else (r.get("floor_paper_cm") or 0.0) + GOAL_MARGIN_CM

        # a paper-set bound needs the level's floor: without its kinematics result the level is not judged
        cells = [r for r in rows if variant in r["drl"] and (fine or r.get("floor_paper_cm") is not None)]
        unjudged = [f"x{r['level']:.2f}" for r in rows if variant in r["drl"] and r not in cells]
        misses = [f"x{r['level']:.2f}: {r['drl'][variant]['mean']:.2f} cm" for r in cells
                  if r["drl"][variant]["mean"] > bound(r)]
        target = f"{GOAL_MARGIN_CM} cm" if fine else f"the paper set's floor + {GOAL_MARGIN_CM} cm"
        line = f"- DRL {variant} <= {target} at every level: {mark(not misses and not unjudged)}"
        if misses:
            line += f" ({', '.join(misses)})"
        if unjudged:
            line += f"; not judged at {', '.join(unjudged)}: no floor there yet (its kinematics job is not current)"
        unreachable = [f"x{r['level']:.2f} ({r['floor_fine_cm']:.2f} cm)" for r in cells
                       if fine and (r.get("floor_fine_cm") or 0.0) > GOAL_MARGIN_CM]
        if unreachable:
            line += f"; the fine set's floor is above {GOAL_MARGIN_CM} cm at {', '.join(unreachable)}: no policy " \
                    "with these actions can meet it there"
        reward = variant.split("/")[0]
        off_optimum = [f"x{r['level']:.2f} ({r['dp_final_paper_set_cm'][reward]:.2f} cm)" for r in cells
                       if not fine and (r.get("dp_final_paper_set_cm") or {}).get(reward, 0.0) > bound(r)]
        if off_optimum:
            line += f"; the {reward} reward's own optimum (DP) ends beyond the bound at {', '.join(off_optimum)}: " \
                    "a policy that maximises it misses there"
        lines.append(line)
    threshold_cm = 100 * TrainConfig().success_threshold_m
    return ("Goals:\n\n" + "\n".join(lines) + "\n\n"
            f"The four variants of the paper and distance rewards end their episodes on success (final distance < "
            f"{threshold_cm:g} cm, in training and in the measured rollout), so nothing pays those policies to go "
            "closer than that.\n")


def _plot_sensitivity(rows: list[dict[str, Any]], variants: list[str], path: Path, robot: str) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    levels = [r["level"] for r in rows]
    ax.plot(levels, [r.get("ik_fk_cm") for r in rows], "s-", label="IK/FK (nominal model)")
    ax.plot(levels, [(r.get("calibrated_ik_fk_cm") or {}).get("mean") for r in rows], "^-",
            label="IK/FK after calibration")
    ax.plot(levels, [r.get("floor_paper_cm") for r in rows], "k--", label="lattice floor, paper set")
    ax.plot(levels, [r.get("floor_fine_cm") for r in rows], "k:", label="lattice floor, fine set")
    for v in variants:
        stats = [r["drl"].get(v) for r in rows]
        mean = [s["mean"] if s else np.nan for s in stats]
        std = [s["std"] if s else np.nan for s in stats]
        ax.errorbar(levels, mean, yerr=std, marker="o", capsize=3, label=f"DRL {v}")
    ax.set_xlabel("link scale (x nominal)")
    ax.set_ylabel("final error (cm)")
    ax.set_title(f"Sensitivity to link lengths: {robot}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


# -- reward curves (networks, robots) --------------------------------------------------------------

def curves_section(summary: dict[str, Any], figures: Path, command: str, name: str, title: str,
                   compare_spread: bool = False) -> str:
    """One figure of the groups' mean reward curves with min-max shading, a table of finals and, with
    `compare_spread`, whether two groups lie within one spread of each other."""
    path = _plot_curves(summary["groups"], figures / f"{name}.png", title)
    header = ["run", "seeds", "final eval success", "final eval distance (cm)", "wall-clock (s)",
              "last-epoch avg return"]
    body = [[g["label"], str(g["seeds"]), fmt(g["success"]), fmt(g["final_distance_cm"]), fmt(g["wall_s"], 0),
             fmt(g["last_return"])] for g in summary["groups"]]
    goal = spread_goal(summary["groups"]) if compare_spread else ""
    return markdown_table(header, body) + "\n\n" + goal + figure_block(path, title, command)


def spread_goal(groups: list[dict[str, Any]]) -> str:
    """For two groups: whether their final success lies within one spread (std) of each other."""
    if len(groups) != 2:
        return ""
    a, b = (g["success"] for g in groups)
    ok = abs(a["mean"] - b["mean"]) <= max(a["std"], b["std"])
    return (f"{groups[0]['label']} and {groups[1]['label']} within one spread of each other (final success): "
            f"{'met' if ok else 'NOT met'}.\n\n")


def _plot_curves(groups: list[dict[str, Any]], path: Path, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    for g in groups:
        epochs = np.asarray(g["curve"]["epoch"], dtype=float)
        mean, lo, hi = (np.asarray(g["curve"][k], dtype=float) for k in ("mean", "min", "max"))
        ax.plot(epochs, mean, label=g["label"])
        ax.fill_between(epochs, lo, hi, alpha=0.25)
    ax.set_xlabel("epoch")
    ax.set_ylabel("average reward per episode")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


# -- sim to real -----------------------------------------------------------------------------------

def sim_to_real_section(summary: dict[str, Any], figures: Path, command: str) -> str:
    """Nominal policy on scaled mock CAN arms beside the fine-tuned one, per robot and level."""
    reached = f"share < {summary['reached_cm']:g} cm"
    header = ["robot", "link scale", "seeds", "IK/FK, nominal model (cm)", "fine-set floor (cm)",
              "nominal policy on mock CAN arm (cm)", reached, "fine-tuned policy on mock CAN arm (cm)", reached,
              "fine-tune env steps (budget)", "fault reruns"]
    body = [[r["robot"], f"{r['level']:.2f}", str(r["seeds"]), fmt(r.get("ik_fk_cm")), fmt(r["floor_fine_cm"]),
             fmt(r["nominal_cm"]), fmt(r["nominal_reached"]), fmt(r["finetuned_cm"]), fmt(r["finetuned_reached"]),
             f"{fmt(r['finetune_steps'], digits=0)} ({r['finetune_budget']})", str(r["faults_rerun"])]
            for r in summary["rows"]]
    return ("Final error in cm of deployed episodes through the CAN backend (mock motors, pybullet plant "
            "with scaled links); std over the episodes of every seed. IK/FK: the open-loop baseline on the "
            f"same arm (IK on the nominal model, FK of the scaled arm). {summary['recipe']} An episode that a "
            "fault ended (the arm stops) is run again on a fresh arm; the last column counts these reruns, whose "
            "faulted attempts never enter the errors.\n\n"
            + markdown_table(header, body) + "\n")
