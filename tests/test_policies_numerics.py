"""Subnormal floats are flushed to zero once training has started (they make Adam ~7x slower)."""

import subprocess
import sys

import pytest
import torch

SUPPORTED = torch.backends.cpu.get_cpu_capability() != "DEFAULT"  # x86 SIMD: FTZ/DAZ exist


def assert_prints_flushed(code: str) -> None:
    """Run `code` in a fresh Python (the flush must come before torch starts its worker threads)."""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "flushed" in done.stdout


@pytest.mark.skipif(not SUPPORTED, reason="no flush-to-zero mode on this CPU")
def test_an_agent_flushes_subnormals_in_its_process_and_torch_worker_threads():
    code = (
        "import dataclasses, numpy as np, torch\n"
        "from policies.agent import DQNAgent\n"
        "from policies.presets import get_preset\n"
        # made before the flush (which would turn 1e-39 into 0) and without starting torch's threads;
        # large enough that torch multiplies it on its worker threads
        "big = torch.from_numpy(np.full(1 << 20, 1e-39, dtype=np.float32))\n"
        "DQNAgent(dataclasses.replace(get_preset('fast'), aux_weight=0.0, num_threads=2, learning_starts=32,"
        " replay_capacity=200), 6)\n"
        "assert torch.count_nonzero(big * 1.0).item() == 0\n"
        "print('flushed')\n"
    )
    assert_prints_flushed(code)


@pytest.mark.skipif(not SUPPORTED, reason="no flush-to-zero mode on this CPU")
def test_the_command_line_flushes_before_any_command_runs():
    code = (
        "import numpy as np, torch\n"
        "import reach_stack.cli as cli\n"
        "big = torch.from_numpy(np.full(1 << 20, 1e-39, dtype=np.float32))\n"
        "seen = []\n"
        "def probe(args):\n"
        "    seen.append(torch.count_nonzero(big * 1.0).item())\n"
        "    return 0\n"
        "parser = cli.build_parser()\n"
        "cli.build_parser = lambda: parser\n"
        "args = parser.parse_args(['robots'])\n"
        "parser.parse_args = lambda argv=None: args\n"
        "args.func = probe\n"
        "torch.set_num_threads(2)\n"
        "assert cli.main([]) == 0 and seen == [0], seen\n"
        "print('flushed')\n"
    )
    assert_prints_flushed(code)
