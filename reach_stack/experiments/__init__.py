"""The paper's experiments as sweeps: sensitivity to link lengths, the two networks, both robots,
sim-to-"real" on mock CAN arms; and the report that gathers them.

Each experiment is a grid of jobs (`grid`), run by local processes or Ray (`runner`), one run
folder per job; `report` turns the results folders into docs/results/. Modules load lazily: the
registry maps a name to the module that defines its `EXPERIMENT`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from reach_stack.errors import unknown

if TYPE_CHECKING:  # the grid pulls in torch: keep `import reach_stack.experiments` light for the CLI
    from reach_stack.experiments.grid import Experiment

EXPERIMENT_MODULES: dict[str, str] = {
    "sensitivity": "reach_stack.experiments.sensitivity",
    "networks": "reach_stack.experiments.networks",
    "robots": "reach_stack.experiments.robots",
    "sim-to-real": "reach_stack.experiments.sim_to_real",
    "transfer": "reach_stack.experiments.transfer",
}


def list_experiments() -> list[str]:
    """The experiment names, in the paper's order."""
    return list(EXPERIMENT_MODULES)


def get_experiment(name: str) -> Experiment:
    """The experiment called `name`; raises UnknownNameError listing the valid ones."""
    if name not in EXPERIMENT_MODULES:
        raise unknown("experiment", name, list_experiments())
    return importlib.import_module(EXPERIMENT_MODULES[name]).EXPERIMENT
