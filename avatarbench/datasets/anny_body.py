"""Anny (Apache-2.0 code, CC0 MakeHuman assets) as a 24-part SMPL-like body model.

Anny's 104 bones are grouped into SMPL's 24 parts: the skinning weights of a group's bones are
summed (rows still sum to 1), and a part's joint is the head of the group's main bone (the mean
of the toe or finger roots for the foot and hand parts). The model then poses with the same
24-joint linear blend skinning as an SMPL file, so the 24-part Anny body can be exported in
SMPL's layout and posed identically by `SMPLBody` (a chain such as neck01-03 therefore bends as
one rigid part). Anny's rest pose, an A-pose, is the canonical pose. Anny's frame (Z up, facing
-Y) is converted to SMPL's (Y up, facing +Z) here, once.

Only Anny's own open topologies are used; its ``smpl`` / ``smplx`` topologies download
non-commercial data and are refused.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import torch

from avatarbench.datasets.body import BodyModel, BodyModelError, part_joint_regressor, write_smpl_layout
from avatarbench.datasets.skeleton import N_PARTS, SMPL_PART_NAMES

__all__ = ["AnnyBody", "PHENOTYPES", "ADULT_PHENOTYPE", "PART_BONES", "anny_cache_dir", "sample_adult_shapes"]

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
# gender 0 = male, 1 = female; Anny age 0.8 is about 40 years (0.77-0.83 spans 18-64).
ADULT_PHENOTYPE = (0.5, 0.8, 0.5, 0.5, 0.5, 0.5)

DEFAULT_TOPOLOGY = "anny-noeyes-notongue"  # one watertight genus-0 body, 13,348 vertices
LIGHT_TOPOLOGY = "notoes_collapse10pc"  # one watertight body, 1,229 vertices, for smoke runs
_REFUSED = ("smpl", "smplx")

# Anny -> SMPL axes: (x, y, z) -> (x, z, -y); +x stays the body's left in both.
ANNY_TO_SMPL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _side(s: str) -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
    toes = tuple(f"toe{t}-{k}.{s}" for t, n in ((1, 2), (2, 3), (3, 3), (4, 3), (5, 3)) for k in range(1, n + 1))
    fingers = tuple(f"finger{f}-{k}.{s}" for f in range(1, 6) for k in range(1, 4))
    return {
        "hip": ((f"upperleg01.{s}", f"upperleg02.{s}"), (f"upperleg01.{s}",)),
        "knee": ((f"lowerleg01.{s}", f"lowerleg02.{s}"), (f"lowerleg01.{s}",)),
        "ankle": ((f"foot.{s}",), (f"foot.{s}",)),
        "foot": (toes, tuple(f"toe{t}-1.{s}" for t in range(1, 6))),
        "collar": ((f"clavicle.{s}", f"shoulder01.{s}"), (f"clavicle.{s}",)),
        "shoulder": ((f"upperarm01.{s}", f"upperarm02.{s}"), (f"upperarm01.{s}",)),
        "elbow": ((f"lowerarm01.{s}", f"lowerarm02.{s}"), (f"lowerarm01.{s}",)),
        "wrist": ((f"wrist.{s}",) + tuple(f"metacarpal{i}.{s}" for i in range(1, 5)), (f"wrist.{s}",)),
        "hand": (fingers, tuple(f"finger{f}-1.{s}" for f in range(2, 6))),
    }


# part -> (Anny bones whose weights it takes, bones whose heads' mean is its joint)
PART_BONES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "pelvis": (("root", "pelvis.L", "pelvis.R", "spine05"), ("upperleg01.L", "upperleg01.R")),
    "spine1": (("spine04", "spine03"), ("spine04",)),
    "spine2": (("spine02",), ("spine02",)),
    "spine3": (("spine01",), ("spine01",)),
    "neck": (("neck01", "neck02", "neck03"), ("neck01",)),
    "head": (("head", "eye.L", "eye.R"), ("head",)),
    **{f"left_{k}": v for k, v in _side("L").items()},  # Anny's .L is the body's left (+x)
    **{f"right_{k}": v for k, v in _side("R").items()},
}


# torch's thread count while Anny builds and reads its cache (see `_load_anny`)
ANNY_BUILD_THREADS = 2


def anny_cache_dir() -> Path:
    """Where Anny keeps its cache: ``ANNY_CACHE_DIR`` if set, else under the toolkit's cache,
    in a folder named for the thread count it is built with (`_load_anny`), so a cache built
    before that rule is not read."""
    env = os.environ.get("ANNY_CACHE_DIR")
    if env:
        return Path(env)
    root = os.environ.get("AVATARBENCH_CACHE") or Path.home() / ".cache" / "avatarbench"
    return Path(root) / f"anny-threads{ANNY_BUILD_THREADS}"


def sample_adult_shapes(n: int, seed: int = 0, spread: str = "moderate") -> torch.Tensor:
    """(n, 6) Anny phenotypes of adults (order `PHENOTYPES`), deterministic for a seed: any
    gender, age 0.77-0.83 (18-64 years). ``spread="moderate"``: muscle, weight and height in
    0.3-0.7 and mostly ideal proportions (0-0.5), as CAPE-like avatar data; ``"wide"``: muscle,
    weight, height and proportions over their whole range 0-1 (the off-mean shapes body fitting
    must recover, LVD's point)."""
    if spread not in _SHAPE_SPREADS:
        raise BodyModelError(f"unknown shape spread {spread!r}; known: {', '.join(_SHAPE_SPREADS)}")
    lo, hi, prop_hi = _SHAPE_SPREADS[spread]
    rng = np.random.default_rng(seed)
    shapes = np.stack(
        [
            rng.uniform(0.0, 1.0, n),
            rng.uniform(0.77, 0.83, n),
            rng.uniform(lo, hi, n),
            rng.uniform(lo, hi, n),
            rng.uniform(lo, hi, n),
            rng.uniform(0.0, prop_hi, n),
        ],
        axis=1,
    )
    return torch.as_tensor(shapes, dtype=torch.float64)


_SHAPE_SPREADS = {"moderate": (0.3, 0.7, 0.5), "wide": (0.0, 1.0, 1.0)}  # muscle/weight/height range, proportions max


class AnnyBody(BodyModel):
    """Anny grouped into the 24 SMPL parts; a shape is a (B, 6) phenotype tensor
    (gender, age, muscle, weight, height, proportions), see `PHENOTYPES`."""

    shape_size = len(PHENOTYPES)

    def __init__(self, topology: str = DEFAULT_TOPOLOGY):
        if topology.split("-")[0].split("_")[0] in _REFUSED:
            raise BodyModelError(f"Anny topology {topology!r} downloads non-commercial SMPL data; not allowed")
        self.topology = topology
        self._model = _load_anny(topology)
        labels = list(self._model.bone_labels)
        index = {b: i for i, b in enumerate(labels)}
        assigned = [b for bones, _ in PART_BONES.values() for b in bones]
        if sorted(assigned) != sorted(labels):
            raise BodyModelError(f"Anny's bones do not match the 24-part grouping: "
                                 f"unassigned {sorted(set(labels) - set(assigned))}")
        group = np.zeros((len(labels), N_PARTS))
        self._joint_bones = []
        for j, part in enumerate(SMPL_PART_NAMES):
            bones, joint_bones = PART_BONES[part]
            group[[index[b] for b in bones], j] = 1.0
            self._joint_bones.append([index[b] for b in joint_bones])
        from anny.skinning.skinning import dense_bone_weights

        dense = dense_bone_weights(self._model.vertex_bone_weights, self._model.vertex_bone_indices,
                                   self._model.bone_count).detach().cpu().numpy().astype(np.float64)
        self.skinning_weights = dense @ group
        self.faces = self._model.get_triangular_faces().detach().cpu().numpy().astype(np.int64)
        self._to_smpl = torch.as_tensor(ANNY_TO_SMPL)

    def default_shape(self, batch: int = 1) -> torch.Tensor:
        return torch.tensor([ADULT_PHENOTYPE] * batch, dtype=torch.float64)

    def rest_state(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest vertices (B, V, 3) and joints (B, 24, 3) of phenotypes (B, 6), SMPL frame."""
        shape = torch.as_tensor(shape, dtype=torch.float64).reshape(-1, self.shape_size)
        out = self._model(phenotype_kwargs=shape)
        vertices = out["rest_vertices"] @ self._to_smpl.T
        heads = out["rest_bone_heads"] @ self._to_smpl.T
        joints = torch.stack([heads[:, idx].mean(dim=1) for idx in self._joint_bones], dim=1)
        return vertices, joints

    def rest_vertices(self, shape: torch.Tensor) -> torch.Tensor:
        return self.rest_state(shape)[0]

    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        return self.rest_state(shape)[1]

    def export_smpl_layout(self, path: str | os.PathLike, shape: torch.Tensor | None = None) -> Path:
        """Write this model for one ``shape`` (default: `ADULT_PHENOTYPE`) in SMPL's file layout:
        the shaped rest mesh as ``v_template``, zero shape and pose blend shapes, and a
        minimum-norm joint regressor that reproduces the joints exactly."""
        shape = self.default_shape() if shape is None else torch.as_tensor(shape, dtype=torch.float64).reshape(1, -1)
        verts, joints = (t[0].detach().cpu().numpy() for t in self.rest_state(shape))
        regressor = part_joint_regressor(verts, joints, self.skinning_weights)
        return write_smpl_layout(
            path, v_template=verts, shapedirs=np.zeros((self.n_vertices, 3, 1)),
            posedirs=np.zeros((self.n_vertices, 3, 9 * (N_PARTS - 1))), j_regressor=regressor,
            weights=self.skinning_weights, faces=self.faces,
        )


_MODELS: dict[str, object] = {}
# the module of Anny's Warp skinning kernels (its default skinning where Warp is installed)
ANNY_WARP_MODULE = "anny.skinning.warp_skinning"


# what Warp's native library prints on stderr, at initialisation, on every machine without an
# NVIDIA driver: the toolkit's normal case (a CPU run), and a `--device cuda` run there fails in
# torch with its own error first
WARP_NO_DRIVER_LINE = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver."


def _init_warp_without_driver_warning(warp) -> None:
    """Initialise Warp with its native stderr captured, then pass on everything it printed
    except the missing-driver line (C code writes to file descriptor 2, which Python's
    ``sys.stderr`` redirection does not see)."""
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            warp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode(errors="replace")
    kept = [line for line in text.splitlines(keepends=True) if not line.startswith(WARP_NO_DRIVER_LINE)]
    if kept:
        sys.stderr.write("".join(kept))
        sys.stderr.flush()


def _quiet_warp() -> None:
    """Keep NVIDIA Warp (Anny's skinning kernels) from printing its start-up banner and module
    loads on stdout, which belongs to the toolkit's tables, and its missing-driver warning on a
    machine without a GPU; its other warnings still show."""
    try:
        import warp
    except ImportError:
        return
    if warp.config.log_level <= warp.LOG_INFO:
        warp.config.log_level = warp.LOG_WARNING
    _init_warp_without_driver_warning(warp)
    # Warp compiles CPU kernels for the host (-march=native, FMA contraction), so the same
    # skinning could round differently on another CPU; Anny's kernels are compiled for the
    # generic x86-64 / aarch64 target without contraction instead, so the body's vertices do
    # not depend on the machine (measured: the same data, at the same speed, on this one).
    warp.set_module_options({"cpu_compiler_flags": "", "fuse_fp": False}, module=ANNY_WARP_MODULE)


def _load_anny(topology: str):
    """Construct (once per process) Anny for a topology, with its cache under the toolkit's
    cache unless ANNY_CACHE_DIR is set; says so on the console when it builds the cache."""
    if topology in _MODELS:
        return _MODELS[topology]
    cache = anny_cache_dir()
    first = not cache.exists() or not any(cache.iterdir())
    if first:
        print(f"avatarbench: building Anny's cache for {topology!r} under {cache} "
              "(once; about a minute; set ANNY_CACHE_DIR to move it)", file=sys.stderr)
    cache.mkdir(parents=True, exist_ok=True)
    _quiet_warp()
    import anny
    import anny.paths

    anny.paths.set_anny_cache_path(cache)
    import torch

    # The compact topologies' blendshape basis comes from an SVD whose singular vectors, within
    # nearly repeated singular values, depend on LAPACK's thread count (one thread gives
    # another basis of the same span; the bodies then differ by 1e-16 m, which the cloth
    # simulation grows to centimetres). The cache is therefore built, and read, with a fixed
    # count, the one the shipped data were made with.
    threads = torch.get_num_threads()
    torch.set_num_threads(ANNY_BUILD_THREADS)
    try:
        model = anny.Anny(topology=topology)
    except Exception as exc:
        raise BodyModelError(f"cannot build Anny topology {topology!r}: {type(exc).__name__}: {exc}") from exc
    finally:
        torch.set_num_threads(threads)
    _MODELS[topology] = model
    return model
