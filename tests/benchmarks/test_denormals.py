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


def test_kd_trees_build_under_the_flag_on_the_points_that_overflowed_scipys_stack():
    # The vertices of a NASA mesh of metaavatar-cpu (subject11, every fifth frame): with the flag
    # set, SciPy 1.17's cKDTree recursed until the stack overflowed while building on them. In a
    # subprocess, since that failure is a segfault; the flag must be back on after the build.
    from pathlib import Path

    data = Path(__file__).parents[1] / "metrics" / "data" / "ftz_kdtree_points.npz"
    script = textwrap.dedent(f"""
        import numpy as np
        from avatarbench.benchmarks.denormals import denormals_flushed, denormals_kept, flush_denormals
        from avatarbench.geometry import kd_tree
        from avatarbench.metrics.distances import nearest_neighbor
        points = np.load({str(data)!r})["points"]
        supported = flush_denormals()
        before = denormals_flushed()
        with denormals_kept():
            inside = denormals_flushed()
        tree = kd_tree(points)
        after = denormals_flushed()
        d, i = nearest_neighbor(points[::7] + [0.0, 0.0, 0.002], points)
        print(supported, before, inside, after, tree.n, float(d.max()), int((i == np.arange(0, len(points), 7)).sum()))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    supported, before, inside, after, n, dmax, same = done.stdout.split()
    if supported != "True":
        pytest.skip("this CPU has no flush-to-zero mode (not x86); nothing to flush")
    assert (before, inside, after) == ("True", "False", "True")
    assert int(n) == 11652
    assert float(dmax) <= 0.002 + 1e-12  # each shifted point is at most 2 mm from its own vertex
    assert int(same) > 0.9 * (11652 / 7)  # and nearly always that vertex is the nearest one
