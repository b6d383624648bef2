"""Keeping the optimizer's state out of the subnormal floats, where x86 arithmetic is slow.

Adam's first moment of a weight whose gradient is zero (the fc weights of features that a ReLU keeps
at zero) decays by beta1 = 0.9 per update, down through the subnormal range below 1.2e-38, where x86
takes a slow path: late in a random-target run 55 % of the first moments were subnormal and one fused
Adam step took 5.5 ms instead of 0.6 on an AMX-capable x86 (docs/tuning.md, "Subnormal Adam moments swept
to zero every 16 updates"). Where that is so (policies.cpu measures it), the agent sets the subnormal
entries of its optimizer state to zero every few updates; on an AMD EPYC (AVX2) a fused Adam step on
subnormal moments took as long as on normal ones, and the agent does not sweep. A process-wide flush-to-zero mode
would do it for free, but it changes the arithmetic of everything else in the process (numpy, the
kinematics, the CAN codec; hypothesis refuses to run under it), so it is not used.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

SMALLEST_NORMAL = torch.finfo(torch.float32).tiny  # 1.18e-38
SWEEP_EVERY_UPDATES = 16
"""A moment decaying by 0.9 per update spends about 150 updates among the subnormals before it underflows
to zero: sweeping every 16 keeps at most a tenth of them there. A sweep of DRL1's moments takes ~2 ms on
2 threads, 0.13 ms per update."""


def zero_subnormals_(tensors: Iterable[torch.Tensor]) -> None:
    """Set the subnormal entries of float32 `tensors` to zero, in place (0 has the sign of the entry)."""
    for t in tensors:
        t.masked_fill_(t.abs() < SMALLEST_NORMAL, 0.0)


def count_subnormals(tensors: Iterable[torch.Tensor]) -> int:
    """How many entries of float32 `tensors` are subnormal (nonzero, below the smallest normal)."""
    return sum(int(((t != 0) & (t.abs() < SMALLEST_NORMAL)).sum()) for t in tensors)


def optimizer_moments(optimizer: torch.optim.Optimizer) -> list[torch.Tensor]:
    """The float32 running moments an optimizer keeps per parameter (Adam: exp_avg and exp_avg_sq)."""
    return [v for state in optimizer.state.values() for k, v in state.items()
            if k.startswith("exp_avg") and isinstance(v, torch.Tensor) and v.dtype == torch.float32]
