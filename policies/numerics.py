"""Process-wide floating-point settings of training.

Adam's first moment of a weight whose gradient is zero (the fc weights of features that a ReLU keeps
at zero) decays by beta1 = 0.9 per update, down through the subnormal range below 1.2e-38, where x86
arithmetic takes a slow path: late in a random-target run a quarter of the moments are subnormal and
one fused Adam step takes 5.6 ms instead of 0.8 (one update 17.5 ms instead of 13.2; docs/tuning.md,
"Session 9"). Treating subnormals as zero changes only values below 1.2e-38 (float32) and
2.2e-308 (float64).
"""

from __future__ import annotations

import torch


def flush_denormals() -> bool:
    """Flush subnormal floats to zero (x86 FTZ and DAZ) in the calling thread, and so in the torch worker
    threads started after this call (a new thread inherits its creator's floating-point mode: call it
    before the first parallel torch operation of the process). Returns False where the CPU has no such
    mode (then nothing changes)."""
    return bool(torch.set_flush_denormal(True))
