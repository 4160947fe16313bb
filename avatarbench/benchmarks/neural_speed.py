"""`avatarbench bench neural`: the neural parts' CPU costs against named peers, in one run.

* an SDF training step of the MLP ablation's network (softplus, beta 100, weights spread as
  a trained one's; 3 frames x 3,000 points, 95 inputs; IGR / SIREN loss with its gradient
  terms), with denormals flushed (`benchmarks.denormals`, what the runner does) vs
  not. Each variant runs in its own process, since the flag is inherited by torch's threads
  only when they start;
* grid evaluation for mesh extraction (`methods.nn.extraction.evaluate_grid`) of the same
  network's SDF at its sphere initialisation (radius 0.5): coarse-to-fine (coarse 8, refined
  in steps of 2) vs every sample of the grid;
* marching cubes on that grid: VTK's flying edges vs libigl.

It prints medians over ``repeats`` runs and the peer's time over ours.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

from avatarbench.benchmarks.metrics_speed import _median_seconds, _print_table

__all__ = ["main", "sdf_step_seconds"]


def _softplus_sdf_network(trained_spread: bool = False, seed: int = 0):
    """The MLP ablation's smoke network (95 inputs, 3 x 64 softplus) with IGR's sphere
    initialisation. ``trained_spread``: the first layer's weights x2.5 and its pose columns
    N(0, 0.25), so that every layer's pre-activations spread as in the trained smoke MLP (std
    about 0.5, measured 0.42-0.53 there). At the sphere initialisation they spread by about
    0.1, too little to underflow, and a step there shows no denormals."""
    from functools import partial

    import torch

    from avatarbench.methods.ablations import geometric_init
    from avatarbench.methods.nn.mlp import MLP

    torch.manual_seed(seed)
    net = MLP(3 + 92, 64, 3, 1, activation=partial(torch.nn.Softplus, beta=100.0))
    geometric_init(net, xyz_features=3)
    if trained_spread:
        first = net[0]
        with torch.no_grad():
            first.weight.mul_(2.5)
            first.weight[:, 3:].normal_(0.0, 0.25)
    return net


def sdf_step_seconds(repeats: int, threads: int = 2) -> float:
    """Median seconds of one Adam step of the IGR / SIREN loss on the MLP ablation's network
    (in this process, with its current denormal mode)."""
    import numpy as np
    import torch

    from avatarbench.methods.nn.sdf_loss import sdf_and_gradient, sdf_loss

    torch.set_num_threads(threads)
    net = _softplus_sdf_network(trained_spread=True)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    rng = np.random.default_rng(0)
    direction = rng.normal(size=(3, 1500, 3))
    on = 0.5 * direction / np.linalg.norm(direction, axis=-1, keepdims=True)  # the initial sphere
    points = np.concatenate([on, rng.uniform(-1, 1, (3, 1500, 3))], axis=1)
    pose = rng.normal(0, 0.2, (3, 1, 92)).repeat(3000, axis=1)
    x = torch.as_tensor(np.concatenate([points, pose], -1), dtype=torch.float32)
    normals = torch.as_tensor(np.concatenate([2 * on, np.zeros((3, 1500, 3))], 1), dtype=torch.float32)
    on_mask = (torch.arange(3000) < 1500).expand(3, -1)

    def step():
        f, g = sdf_and_gradient(lambda y: net(torch.cat([y, x[..., 3:]], -1))[..., 0], x[..., :3])
        loss = sdf_loss(f, g, on_mask, normals=normals)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return _median_seconds(step, repeats)


def _step_in_subprocess(flush: bool, repeats: int) -> float:
    code = ("import json\n"
            "from avatarbench.benchmarks.denormals import flush_denormals\n"
            f"if {flush}: flush_denormals()\n"
            "from avatarbench.benchmarks.neural_speed import sdf_step_seconds\n"
            f"print(json.dumps(sdf_step_seconds({repeats})))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return float(json.loads(out.strip().splitlines()[-1]))


def main(repeats: int = 5, quick: bool = False, out=sys.stdout) -> int:
    import numpy as np
    import torch

    from avatarbench.benchmarks.denormals import flush_denormals
    from avatarbench.methods.nn.extraction import evaluate_grid, marching_cubes

    flush_denormals()
    resolution = 65 if quick else 257
    print(f"avatarbench bench neural: python {platform.python_version()}, torch {torch.__version__}, "
          f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}; median of {repeats} runs",
          file=out)
    rows: list[tuple[str, str, float, float | None, str]] = []
    steps = max(3, repeats * 2)
    rows.append(("softplus MLP SDF step", "denormals flushed", _step_in_subprocess(True, steps), None, ""))
    rows.append(("softplus MLP SDF step", "denormals kept", _step_in_subprocess(False, steps), None, "peer"))

    net = _softplus_sdf_network()
    pose = torch.zeros(92)

    def sdf(x):
        return net(torch.cat([x, pose.expand(len(x), -1)], -1))[:, 0]

    label = f"SDF grid {resolution}^3"
    queries = {}

    def grid(coarse):
        values, queries[coarse] = evaluate_grid(sdf, shape=resolution, coarse=coarse)
        return values

    rows.append((label, "coarse-to-fine (coarse 8)", _median_seconds(lambda: grid(8), repeats), None, ""))
    # warmed up by the coarse-to-fine runs; at 257^3 one run is ~17M queries
    rows.append((label, "every sample", _median_seconds(lambda: grid(1), max(1, repeats // 5), warm_up=False),
                 None, "peer"))
    values = grid(8)
    label = f"marching cubes {resolution}^3"
    lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    rows.append((label, "VTK flying edges", _median_seconds(lambda: marching_cubes(values, lo, hi), repeats), None, ""))
    rows.append((label, "libigl", _median_seconds(lambda: marching_cubes(values, lo, hi, backend="igl"), repeats),
                 None, "peer"))
    _print_table(rows, out)
    print(f"network queries of the {resolution}^3 grid: coarse-to-fine {queries[8]:,}, every sample {queries[1]:,}",
          file=out)
    return 0
