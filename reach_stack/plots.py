"""PNG plots of runs (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _floats(rows: Sequence[dict[str, str]], key: str) -> list[float]:
    out = []
    for r in rows:
        try:
            out.append(float(r[key]))
        except (KeyError, TypeError, ValueError):
            out.append(float("nan"))
    return out


def plot_reward_curve(metrics: Sequence[dict[str, str]], evals: Sequence[dict[str, str]], path: Path,
                      title: str = "") -> Path:
    """Average reward per 500-step epoch (the paper's Fig. 1) with training and evaluation success."""
    # layout "tight" is laid out in savefig's one draw (fig.tight_layout() would draw the figure once more)
    fig, (ax_r, ax_s) = plt.subplots(2, 1, figsize=(7, 6), sharex=True, layout="tight")
    epochs = _floats(metrics, "epoch")
    ax_r.plot(epochs, _floats(metrics, "avg_episode_return"), label="average episode return")
    ax_r.set_ylabel("average reward per episode")
    ax_r.grid(alpha=0.3)
    ax_r.legend(loc="lower right")
    ax_s.plot(epochs, _floats(metrics, "success_rate"), label="training episodes (with exploration)")
    if evals:
        steps = _floats(evals, "step")
        epoch_steps = (float(metrics[0]["step"]) / max(float(metrics[0]["epoch"]), 1.0)) if metrics else 500.0
        ax_s.plot([s / epoch_steps for s in steps], _floats(evals, "success_rate"), "o-",
                  label="greedy evaluation")
    ax_s.set_ylabel("success rate")
    ax_s.set_xlabel("epoch (500 steps)")
    ax_s.set_ylim(-0.05, 1.05)
    ax_s.grid(alpha=0.3)
    ax_s.legend(loc="lower right")
    fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
