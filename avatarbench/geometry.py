"""Mesh value type, mesh I/O (PLY / OBJ / NPZ) and validation.

Everything inside avatarbench is in metres, float64 vertices and int64 faces. Meshes are read
without any processing (no vertex merging, no reordering), because registered meshes are
compared vertex by vertex and a reordered vertex would silently break V2V.
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

__all__ = [
    "Mesh",
    "MeshError",
    "MeshReport",
    "load_mesh",
    "save_mesh",
    "sample_surface",
    "kd_tree",
    "atomic_write_bytes",
    "icosphere",
    "box",
    "NormalisingCube",
]

MESH_SUFFIXES = (".ply", ".obj", ".npz")


@dataclass(frozen=True)
class NormalisingCube:
    """An axis-aligned cube that maps to [-1, 1]^3: x_n = (x - centre) / half_size (metres in,
    unitless out). Networks that read coordinates (SDFs, voxel grids) work in such a cube; the
    constructors of its subclasses say how the cube is placed."""

    centre: np.ndarray
    half_size: float

    def normalise(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x) - self.centre) / self.half_size

    def denormalise(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x) * self.half_size + self.centre


class MeshError(ValueError):
    """A mesh that cannot be used: the message names the mesh (file or role) and the problem."""


@dataclass(frozen=True)
class MeshReport:
    """What `Mesh.validate` found: counts a caller may want to log or act on."""

    n_vertices: int
    n_faces: int
    n_degenerate_faces: int
    n_boundary_edges: int
    n_nonmanifold_edges: int

    @property
    def is_watertight(self) -> bool:
        """Every edge is shared by exactly two faces."""
        return self.n_boundary_edges == 0 and self.n_nonmanifold_edges == 0


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh: ``vertices`` (V, 3) float64 in metres and ``faces`` (F, 3) int64.

    Construction coerces dtypes and checks shapes only; `validate` checks content (empty,
    non-finite, out-of-range indices, degenerate faces) and names the mesh in its errors.
    Arrays are made read-only so a Mesh can be shared without defensive copies.
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str = field(default="mesh", compare=False)

    def __post_init__(self) -> None:
        v = np.array(self.vertices, dtype=np.float64, copy=True)
        f = np.array(self.faces, copy=True)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"{self.name}: vertices must have shape (V, 3), got {v.shape}")
        if f.size == 0:
            f = f.reshape(0, 3)
        if f.ndim != 2 or f.shape[1] != 3:
            raise MeshError(f"{self.name}: faces must have shape (F, 3), got {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
                raise MeshError(f"{self.name}: faces must be integer vertex indices")
        f = f.astype(np.int64)
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    # -- basic properties ---------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def with_vertices(self, vertices: np.ndarray, name: str | None = None) -> "Mesh":
        """Same faces, new vertex positions (e.g. a posed or perturbed copy)."""
        return Mesh(vertices, self.faces, name=name or self.name)

    def triangles(self) -> np.ndarray:
        """(F, 3, 3) corner positions of each face."""
        return self.vertices[self.faces]

    def face_areas(self) -> np.ndarray:
        """(F,) triangle areas in m^2."""
        t = self.triangles()
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    def face_normals(self) -> np.ndarray:
        """(F, 3) unit face normals (right-hand rule on the face's vertex order); zero for
        degenerate faces."""
        t = self.triangles()
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    def vertex_normals(self, weighting: Literal["area", "angle"] = "area") -> np.ndarray:
        """(V, 3) unit vertex normals: the normalised weighted sum of incident face normals.

        ``n_v = normalise(sum_{f ni v} w_{f,v} * nhat_f)`` over the faces f that use vertex v,
        with ``nhat_f`` the unit face normal (right-hand rule) and the weight

        * ``"area"`` (default): ``w_{f,v} = area_f`` in m^2;
        * ``"angle"``: ``w_{f,v} = theta_{f,v}``, the interior angle in radians of face f at
          its corner v (Thuermer & Wuethrich 1998). This is what trimesh's ``vertex_normals``
          computes (checked for 3.9.24, pinned by MetaAvatar's evaluation, and 5.2.5), so
          protocols reproducing MetaAvatar use it. Unlike area weighting, a thin sliver
          contributes little at its sharp corners however long it is.

        A vertex with no incident non-degenerate face gets a zero normal (degenerate faces
        have a zero normal and contribute nothing under either weighting).

        Returns:
            (V, 3) float64, unit length or zero, unitless.
        """
        if weighting not in ("area", "angle"):
            raise ValueError(f"weighting must be 'area' or 'angle', got {weighting!r}")
        t = self.triangles()
        cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])  # |.| = 2 * area, along nhat
        acc = np.zeros_like(self.vertices)
        if weighting == "area":
            for corner in range(3):
                np.add.at(acc, self.faces[:, corner], cross)
        else:
            double_area = np.linalg.norm(cross, axis=1)
            unit = np.divide(cross, double_area[:, None], out=np.zeros_like(cross),
                             where=double_area[:, None] > 0)
            for corner in range(3):
                e1 = t[:, (corner + 1) % 3] - t[:, corner]
                e2 = t[:, (corner + 2) % 3] - t[:, corner]
                # atan2(|e1 x e2|, e1 . e2) keeps sliver angles accurate where arccos of a
                # cosine near 1 would round them to 0; |e1 x e2| is the same at every corner.
                angle = np.arctan2(double_area, np.einsum("ij,ij->i", e1, e2))
                np.add.at(acc, self.faces[:, corner], angle[:, None] * unit)
        norm = np.linalg.norm(acc, axis=1, keepdims=True)
        return np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)

    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounding box: min row, max row."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def edge_use_counts(self) -> np.ndarray:
        """For each undirected edge, how many faces use it (2 everywhere on a closed manifold)."""
        e = self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        # one int64 key per undirected edge: much faster than np.unique(axis=0) on pairs
        key = np.minimum(e[:, 0], e[:, 1]) * max(self.n_vertices, 1) + np.maximum(e[:, 0], e[:, 1])
        _, counts = np.unique(key, return_counts=True)
        return counts

    # -- validation ---------------------------------------------------------------------------
    def validate(self, *, require_faces: bool = True, area_eps: float = 0.0) -> MeshReport:
        """Check the content of the mesh; raise `MeshError` naming the mesh and the problem.

        Raises on: no vertices, no faces (when ``require_faces``), NaN or inf coordinates,
        face indices outside [0, V). Degenerate faces (area <= ``area_eps`` or a repeated
        index) are counted in the report, not raised: scans and marching-cubes output have
        them and the distance metrics are still well defined. The arrays are immutable, so
        the report is computed once per mesh and argument set, and reused.
        """
        key = (require_faces, area_eps)
        cache = self.__dict__.setdefault("_validated", {})
        if key not in cache:
            cache[key] = self._check(require_faces=require_faces, area_eps=area_eps)
        return cache[key]

    def check_content(self, *, require_faces: bool = True) -> None:
        """The cheap part of `validate`: raise `MeshError` on an empty mesh, NaN or inf
        coordinates or out-of-range face indices; no report (for hot paths like rendering)."""
        if self.n_vertices == 0:
            raise MeshError(f"{self.name}: empty mesh (no vertices)")
        if require_faces and self.n_faces == 0:
            raise MeshError(f"{self.name}: empty mesh (no faces)")
        bad = ~np.isfinite(self.vertices).all(axis=1)
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            raise MeshError(
                f"{self.name}: {int(bad.sum())} vertices have NaN or inf coordinates "
                f"(first: vertex {first})"
            )
        if self.n_faces:
            lo, hi = int(self.faces.min()), int(self.faces.max())
            if lo < 0 or hi >= self.n_vertices:
                raise MeshError(
                    f"{self.name}: face indices out of range [0, {self.n_vertices}): "
                    f"min {lo}, max {hi}"
                )
    def _check(self, *, require_faces: bool, area_eps: float) -> MeshReport:
        self.check_content(require_faces=require_faces)
        f = self.faces
        repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
        degenerate = repeated | (self.face_areas() <= area_eps) if self.n_faces else repeated
        counts = self.edge_use_counts() if self.n_faces else np.zeros(0, dtype=np.int64)
        return MeshReport(
            n_vertices=self.n_vertices,
            n_faces=self.n_faces,
            n_degenerate_faces=int(degenerate.sum()),
            n_boundary_edges=int((counts == 1).sum()),
            n_nonmanifold_edges=int((counts > 2).sum()),
        )


# -- I/O --------------------------------------------------------------------------------------
def _umask() -> int:
    mask = os.umask(0o022)  # reading the umask means setting it; put it straight back
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename,
    so a reader never sees a half-written file and an existing file survives a crash. The file
    gets the permissions of a plain ``open``: 0666 less the process's umask."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp creates 0600, private to the writer
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def remove_stale_temporaries(folder: str | os.PathLike, name: str = "*") -> list[Path]:
    """Delete the temporary files that `atomic_write_bytes` left in ``folder`` for targets
    matching the glob ``name`` when its process was killed mid-write (a SIGKILL skips the
    cleanup). Only call this for files no live process is writing. Returns the deleted paths."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = sorted(folder.glob(f".{name}.*.tmp"))
    for tmp in stale:
        tmp.unlink(missing_ok=True)
    return stale


def load_mesh(path: str | os.PathLike, *, validate: bool = True, allow_no_faces: bool = False) -> Mesh:
    """Read a triangle mesh from PLY, OBJ (through trimesh, unprocessed) or NPZ.

    NPZ files hold ``vertices`` (V, 3) and ``faces`` (F, 3). Errors name the file: missing
    file, unknown suffix, unreadable content, point clouds without faces (unless
    ``allow_no_faces``: then an empty file or a point cloud loads as a mesh with no faces,
    for scoring as empty or failed), and (with ``validate``) the content problems of
    `Mesh.validate`.
    """
    path = Path(path)
    name = str(path)
    if not path.is_file():
        raise MeshError(f"{name}: no such file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshError(f"{name}: unsupported mesh format {suffix!r} (use one of {MESH_SUFFIXES})")
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in ("vertices", "faces") if k not in data]
                if missing:
                    raise MeshError(f"{name}: NPZ lacks key(s) {missing}; found {sorted(data)}")
                mesh = Mesh(data["vertices"], data["faces"], name=name)
        except MeshError:
            raise
        except Exception as exc:  # zip errors, bad pickles, truncated files
            raise MeshError(f"{name}: cannot read NPZ ({exc})") from exc
    else:
        import trimesh

        try:
            loaded = trimesh.load(path, process=False, force="mesh", maintain_order=True)
        except Exception as exc:
            raise MeshError(f"{name}: cannot read mesh ({type(exc).__name__}: {exc})") from exc
        faces = getattr(loaded, "faces", None)
        vertices = getattr(loaded, "vertices", None)
        if faces is None or len(faces) == 0:
            if not allow_no_faces:
                raise MeshError(f"{name}: no faces (an empty mesh or a point cloud)")
            try:  # forced to a mesh, a point cloud loses its points: read them as they are
                vertices = getattr(trimesh.load(path, process=False), "vertices", None)
            except Exception:
                vertices = None
            vertices = np.zeros((0, 3)) if vertices is None else np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
            faces = np.zeros((0, 3), dtype=np.int64)
        mesh = Mesh(np.asarray(vertices), np.asarray(faces), name=name)
    if validate:
        mesh.validate()
    return mesh


def save_mesh(mesh: Mesh, path: str | os.PathLike) -> Path:
    """Write ``mesh`` as PLY (binary), OBJ or NPZ, chosen by suffix, atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshError(f"{path}: unsupported mesh format {suffix!r} (use one of {MESH_SUFFIXES})")
    if suffix == ".npz":
        import io

        buf = io.BytesIO()
        np.savez_compressed(buf, vertices=mesh.vertices, faces=mesh.faces)
        data = buf.getvalue()
    elif suffix == ".obj":
        import trimesh

        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        # OBJ goes through text; 17 significant digits make the float64 round trip exact.
        data = tm.export(file_type="obj", digits=17, include_normals=False).encode()
    else:
        data = _binary_ply_float64(mesh)
    atomic_write_bytes(path, data)
    return path


def _binary_ply_float64(mesh: Mesh) -> bytes:
    """Binary little-endian PLY with double coordinates (trimesh's exporter writes float32,
    which would move vertices by up to 1e-7 relative and break exact round trips)."""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment avatarbench\n"
        f"element vertex {mesh.n_vertices}\n"
        "property double x\nproperty double y\nproperty double z\n"
        f"element face {mesh.n_faces}\n"
        "property list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    faces = np.zeros(mesh.n_faces, dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"] = 3
    faces["idx"] = mesh.faces
    return header + mesh.vertices.astype("<f8").tobytes() + faces.tobytes()


# -- sampling ---------------------------------------------------------------------------------
def kd_tree(points: np.ndarray, **kwargs):
    """A `scipy.spatial.cKDTree` of ``points`` (N, 3), built with denormals kept: under the
    harness's flush-to-zero flag its build can recurse without end on some point sets
    (`avatarbench.benchmarks.denormals`). Queries on it are safe either way."""
    from scipy.spatial import cKDTree

    from avatarbench.benchmarks.denormals import denormals_kept

    with denormals_kept():
        return cKDTree(points, **kwargs)


def sample_surface(
    mesh: Mesh, n: int, *, seed: int | np.random.Generator = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``n`` points uniformly by area on the surface.

    Returns ``points`` (n, 3) and ``face_index`` (n,), the face each point lies on (its face
    normal is the sample's normal). Deterministic for a given integer ``seed``; the points are
    returned grouped by face, which also makes later closest-point queries cache-friendly.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    areas = mesh.face_areas()
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise MeshError(f"{mesh.name}: cannot sample a surface of zero area")
    face_index = np.sort(rng.choice(mesh.n_faces, size=n, p=areas / total))
    # Uniform barycentrics by the square-root trick (Osada et al. 2002).
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    t = mesh.triangles()[face_index]
    points = (
        (1.0 - s)[:, None] * t[:, 0]
        + (s * (1.0 - r2))[:, None] * t[:, 1]
        + (s * r2)[:, None] * t[:, 2]
    )
    return points, face_index


# -- analytic shapes (tests, demos, benchmarks) -----------------------------------------------
def icosphere(radius: float = 1.0, subdivisions: int = 4, center=(0.0, 0.0, 0.0)) -> Mesh:
    """A closed, outward-oriented geodesic sphere (20 * 4**subdivisions faces).

    Its vertices lie exactly on the sphere; its faces lie inside it, at most
    ``radius * (1 - cos(edge angle / 2))`` away.
    """
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(np.asarray(s.vertices) + np.asarray(center, dtype=np.float64), s.faces,
                name=f"sphere(r={radius:g})")


def box(extents=(1.0, 1.0, 1.0), center=(0.0, 0.0, 0.0)) -> Mesh:
    """A closed, outward-oriented axis-aligned box of the given side lengths (12 faces)."""
    import trimesh

    b = trimesh.creation.box(extents=extents)
    return Mesh(np.asarray(b.vertices) + np.asarray(center, dtype=np.float64), b.faces,
                name=f"box{tuple(float(e) for e in extents)}")
