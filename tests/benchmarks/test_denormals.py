import subprocess
import sys
import textwrap

import pytest


def test_flush_denormals_reaches_the_threads_torch_starts_after_it():
    # A fresh process: the flag must be set before torch's intra-op pool exists, and the pool's
    # threads must inherit it. A parallel op over 4M float64 denormals, each halved, must give
    # zeros in every chunk (the chunks of the worker thread included), not 5e-311. (Had the
    # pool started before the flag, the worker's half would stay nonzero: checked by hand.)
    script = textwrap.dedent("""
        import torch
        from avatarbench.benchmarks.denormals import flush_denormals
        supported = flush_denormals()
        torch.set_num_threads(2)
        x = torch.full((4_000_000,), 1e-310, dtype=torch.float64)
        y = x * 0.5
        print(supported, int((y != 0).sum()), torch.get_num_threads())
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.split()
    supported, nonzero, threads = out[0] == "True", int(out[1]), int(out[2])
    if not supported:
        pytest.skip("this CPU has no flush-to-zero mode (not x86); nothing to flush")
    assert threads == 2
    assert nonzero == 0


def test_without_the_flag_denormals_survive():
    # the control: the same computation without the flag keeps the denormals, so the test above
    # would fail if flush_denormals did nothing
    script = textwrap.dedent("""
        import torch
        x = torch.full((1000,), 1e-310, dtype=torch.float64)
        print(int(((x * 0.5) != 0).sum()))
    """)
    assert int(subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                              check=True).stdout) == 1000
