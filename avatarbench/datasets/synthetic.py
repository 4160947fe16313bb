"""`synthetic-cape`: a CAPE-like dataset made from the open Anny body model.

Subjects are sampled adult shapes wearing cloth types (`avatarbench.datasets.cloth`) and
performing procedural actions (`avatarbench.datasets.actions`); every frame is a registered,
watertight clothed mesh with its body, pose and skeleton, as CAPE provides. Splits follow
MetaAvatar's use of CAPE: training subjects vs held-out subjects; for a held-out subject,
fine-tuning actions vs unseen test actions (extrapolation) and held-out frames of the
fine-tuning actions (interpolation); data budgets subsample the fine-tuning frames.

Layout under the data directory::

    synthetic-cape/<preset>-seed<seed>-<version>/
        manifest.json  faces.npy  skinning_weights.npy
        <subject>/<cloth>/<action>/<frame:04d>.npz   (keys: `avatarbench.datasets.frame.FRAME_KEYS`)
        <subject>/<cloth>/garments.npy   (V,) int8: which garment of the subject's
                                         ``garments[cloth]`` list covers each vertex, -1 bare

The version is a hash of the generator's version and every parameter; an existing dataset of
the same version is reused, and one folder never holds two versions. A dataset is built in a
temporary folder and renamed into place when complete, so a killed build leaves nothing half
written behind the final name.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import ClassVar, Iterator

import numpy as np
import torch

from avatarbench.datasets.anny_body import LIGHT_TOPOLOGY
from avatarbench.datasets.dataset import Dataset, FrameRef, SplitProtocol
from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.frame import Frame, load_frame_npz
from avatarbench.geometry import Mesh, atomic_write_bytes
from avatarbench.metrics.volume import self_intersecting_vertices

__all__ = ["SyntheticPreset", "PRESETS", "synthesize", "SyntheticCape", "default_data_dir", "GENERATOR_VERSION",
           "SHIPPED_DATA_DIR", "shipped_dataset", "frames_content_sha256", "made_with", "root_turns"]

GENERATOR_VERSION = "6"
DATASET_NAME = "synthetic-cape"


@dataclass(frozen=True)
class SyntheticPreset:
    """Every parameter of a generated dataset (all of them enter its version hash)."""

    name: str
    topology: str
    n_train_subjects: int
    n_test_subjects: int
    cloth_types: tuple[str, ...]
    outfits_per_subject: int
    actions: tuple[str, ...]
    finetune_actions: tuple[str, ...]  # test subjects' fine-tuning actions; the rest are unseen
    frames_per_action: int
    cycles_per_action: int = 1
    interpolation_every: int = 10  # of the fine-tuning actions, frames t % every == offset
    interpolation_offset: int = 5  # are held out for interpolation
    # drop frames where a larger share of the clothed vertices than this sits where the surface
    # crosses itself (`avatarbench.metrics.volume.self_intersecting_vertices`, beyond those of
    # the body model's rest mesh): self-intersecting frames break exact IoU and SDF labels
    max_self_intersecting_share: float = 0.005  # of the mesh's vertices; grazing contacts stay
    shape_spread: str = "moderate"  # `sample_adult_shapes`: "moderate" (CAPE-like) or "wide" (fitting)
    n_val_subjects: int = 0  # validation subjects (after the training ones), split "val"
    # "simulated": garments are cloth simulated by MuJoCo against the moving body
    # (`avatarbench.datasets.cloth_sim`); "layer": a static layer plus bend wrinkles posed by
    # the body's skinning (independent poses, as `random_pose` frames are, cannot be simulated)
    garments: str = "simulated"
    # cloth type of each test subject, in order (empty: the round robin over cloth types), so
    # that the held-out subjects can be chosen to include the loose types
    test_cloth_types: tuple[str, ...] = ()
    # the whole body turned, per frame, on top of its action's pose (a scanned person need not
    # face the scanner): a yaw uniform in +-root_yaw_deg about the vertical, after a tilt of
    # uniform(0, root_tilt_deg) about a horizontal axis of uniform direction; 0 and 0: none
    # (the actions' own pelvis turn only: random_pose turns it at most 30 degrees). Layer
    # garments only (`root_turns`)
    root_yaw_deg: float = 0.0
    root_tilt_deg: float = 0.0

    def __post_init__(self):
        from avatarbench.datasets.actions import ACTIONS
        from avatarbench.datasets.cloth import CLOTH_TYPES

        unknown = [a for a in self.actions if a not in ACTIONS] + [c for c in self.cloth_types if c not in CLOTH_TYPES]
        if unknown:
            raise DatasetError(f"preset {self.name!r}: unknown actions or cloth types {unknown}")
        if not set(self.finetune_actions) < set(self.actions):
            raise DatasetError(f"preset {self.name!r}: finetune_actions must be a proper subset of actions")
        if self.outfits_per_subject > len(self.cloth_types):
            raise DatasetError(f"preset {self.name!r}: more outfits per subject than cloth types")
        if self.test_cloth_types:
            if len(self.test_cloth_types) != self.n_test_subjects or self.outfits_per_subject != 1:
                raise DatasetError(f"preset {self.name!r}: test_cloth_types needs one cloth type per test subject "
                                   "and one outfit per subject")
            if not set(self.test_cloth_types) <= set(self.cloth_types):
                raise DatasetError(f"preset {self.name!r}: test_cloth_types must be among cloth_types")
        if self.garments not in ("simulated", "layer"):
            raise DatasetError(f"preset {self.name!r}: garments must be 'simulated' or 'layer', got {self.garments!r}")
        if not (0.0 <= self.root_yaw_deg <= 180.0 and 0.0 <= self.root_tilt_deg <= 90.0):
            raise DatasetError(f"preset {self.name!r}: root_yaw_deg must be in [0, 180] and root_tilt_deg in [0, 90], "
                               f"got {self.root_yaw_deg} and {self.root_tilt_deg}")
        if self.garments == "simulated" and (self.root_yaw_deg or self.root_tilt_deg):
            raise DatasetError(f"preset {self.name!r}: root_yaw_deg and root_tilt_deg turn posed frames, which "
                               "simulated garments cannot follow; use garments='layer'")
        if self.garments == "simulated" and "random_pose" in self.actions:
            raise DatasetError(f"preset {self.name!r}: random_pose frames are independent poses and cannot be "
                               "simulated; use garments='layer'")


PRESETS: dict[str, SyntheticPreset] = {
    "smoke": SyntheticPreset(
        name="smoke", topology="notoes_collapse10pc", n_train_subjects=2, n_test_subjects=1,
        cloth_types=("shortlong", "coat"), outfits_per_subject=1,
        test_cloth_types=("coat",),  # the held-out subject wears the loose garment
        actions=("walk", "squat", "arm_raise", "kick"), finetune_actions=("walk", "squat", "arm_raise"),
        frames_per_action=10, interpolation_every=5, interpolation_offset=2,
    ),
    "default": SyntheticPreset(
        name="default", topology="anny-noeyes-notongue", n_train_subjects=10, n_test_subjects=4,
        cloth_types=("minimal", "shortshort", "shortlong", "longshort", "longlong", "coat", "baggy"),
        test_cloth_types=("coat", "baggy", "shortshort", "longlong"),  # two loose, two tight
        outfits_per_subject=1,
        actions=("walk", "run", "squat", "arm_raise", "twist", "jumping_jacks", "kick", "reach", "bend"),
        finetune_actions=("walk", "squat", "arm_raise", "twist", "jumping_jacks", "reach"),
        frames_per_action=20,
    ),
    # Body fitting (LVD): many adults of widely spread shape, each in independent random poses,
    # clothed; scans, distance grids and images are derived from each frame when loaded
    # (`avatarbench.datasets.scan`). Anny ships no offline topology of 3-7k vertices (369, 615,
    # 1,229, 12,272, 13,348), so the fitting target is the 1,229-vertex light topology.
    "fitting": SyntheticPreset(
        name="fitting", topology="notoes_collapse10pc", n_train_subjects=48, n_test_subjects=12,
        n_val_subjects=6, cloth_types=("minimal", "shortshort", "shortlong", "longshort", "longlong", "coat"),
        outfits_per_subject=1, actions=("random_pose", "walk"), finetune_actions=("walk",), frames_per_action=8,
        shape_spread="wide", garments="layer",
    ),
}


_HASHED_WHEN_SET = ("shape_spread", "n_val_subjects", "test_cloth_types", "root_yaw_deg", "root_tilt_deg")


def root_turns(preset: SyntheticPreset, seed: int, subject: int, action: str, phase: float) -> np.ndarray | None:
    """(frames_per_action, 3) axis-angle turns of one sequence's frames (`SyntheticPreset`'s
    ``root_yaw_deg`` and ``root_tilt_deg``), drawn from a generator of the dataset's seed, the
    subject, the action and its phase; None when the preset turns nothing."""
    if not (preset.root_yaw_deg or preset.root_tilt_deg):
        return None
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([int(seed), subject, preset.actions.index(action), int(phase * 2**31)])
    n = preset.frames_per_action
    yaw = np.radians(rng.uniform(-preset.root_yaw_deg, preset.root_yaw_deg, n))
    tilt = np.radians(rng.uniform(0.0, preset.root_tilt_deg, n))
    azimuth = rng.uniform(0.0, 2 * np.pi, n)
    tilt_axis = np.stack([np.cos(azimuth), np.zeros(n), np.sin(azimuth)], axis=1)  # horizontal: y is up
    turn = Rotation.from_rotvec(yaw[:, None] * [0.0, 1.0, 0.0]) * Rotation.from_rotvec(tilt[:, None] * tilt_axis)
    return turn.as_rotvec()
# Reference copies of generated data, shipped with the package: the cloth simulation amplifies
# rounding differences between machines (docs/reproducibility.md), so the suites that gate and
# document numbers (`smoke`, `ci`) score these bytes wherever they run, with `source: shipped`.
SHIPPED_DATA_DIR = Path(__file__).resolve().parent / "shipped"
GARMENT_LABELS = "garments.npy"
SIM_TOPOLOGY = LIGHT_TOPOLOGY  # the coarse body garments are cut from and simulated on


def default_data_dir() -> Path:
    """``$AVATARBENCH_DATA`` or ``~/.cache/avatarbench/data``."""
    return Path(os.environ.get("AVATARBENCH_DATA") or Path.home() / ".cache" / "avatarbench" / "data")


def dataset_version(preset: SyntheticPreset, seed: int) -> str:
    """Hash of the generator version, the preset's parameters, the seed and the versions of
    Anny and (for simulated garments) MuJoCo."""
    from importlib.metadata import version

    fields = dataclasses.asdict(preset)
    for f in dataclasses.fields(SyntheticPreset):  # fields added later hash only when set,
        if f.name in _HASHED_WHEN_SET and fields[f.name] == f.default:  # so older versions stay
            del fields[f.name]
    payload = {"generator": GENERATOR_VERSION, "preset": fields, "seed": int(seed),
               "anny": version("anny")}
    if preset.garments == "simulated":  # another engine version may fold the cloth differently
        payload["mujoco"] = version("mujoco")
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def shipped_dataset(preset: str, seed: int = 0) -> Path:
    """The folder of the shipped copy of ``preset`` at ``seed`` (`SHIPPED_DATA_DIR`); a
    `DatasetError` names the shipped ones when there is none."""
    matches = sorted((SHIPPED_DATA_DIR / DATASET_NAME).glob(f"{preset}-seed{int(seed)}-*"))
    matches = [m for m in matches if (m / "manifest.json").is_file()]
    if len(matches) != 1:
        shipped = sorted(p.name for p in (SHIPPED_DATA_DIR / DATASET_NAME).glob("*-seed*-*"))
        raise DatasetError(f"no shipped synthetic-cape data for preset {preset!r}, seed {seed} "
                           f"(shipped: {', '.join(shipped) or 'none'}); generate it instead (source: generated)"
                           if not matches else f"{SHIPPED_DATA_DIR}: several shipped copies of {preset!r} seed {seed}")
    return matches[0]


def _hash_frame(content, arrays) -> None:
    """Add one frame's arrays to the running ``content`` hash: by key name, raw bytes (the one
    definition `synthesize` writes into the manifest and `frames_content_sha256` checks)."""
    for k in sorted(arrays.keys()):
        content.update(np.asarray(arrays[k]).tobytes())


def frames_content_sha256(dataset: "SyntheticCape") -> str:
    """sha256 of every kept frame's arrays, read back from the files in the order `synthesize`
    hashed them (frames in `SyntheticCape.frame_refs` order, each frame's arrays by key name, raw
    bytes): equal to the manifest's ``content_sha256`` when the files are the ones written."""
    content = hashlib.sha256()
    for ref in dataset.frame_refs():
        path = dataset.path / ref.subject / ref.cloth_type / ref.action / f"{ref.index:04d}.npz"
        try:
            with np.load(path, allow_pickle=False) as arrays:
                _hash_frame(content, arrays)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{path}: unreadable frame ({exc})") from exc
    return content.hexdigest()


def made_with() -> dict:
    """What generated data record of their making: the versions of
    `avatarbench.environment.DATA_DEPENDENCIES`, Python, the CPU and torch's settings."""
    import platform

    from avatarbench.environment import DATA_DEPENDENCIES, cpu_model, package_versions, torch_settings

    return {"packages": package_versions(DATA_DEPENDENCIES), "python": platform.python_version(),
            "cpu": cpu_model(), **torch_settings()}


def resolve_preset(preset: str | SyntheticPreset, overrides: dict | None = None) -> SyntheticPreset:
    """A preset by name (or as given), with explicit field overrides."""
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise DatasetError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
        preset = PRESETS[preset]
    if overrides:
        fields = {f.name for f in dataclasses.fields(SyntheticPreset)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise DatasetError(f"unknown preset field(s) {bad}; fields: {', '.join(sorted(fields))}")
        preset = dataclasses.replace(preset, **overrides)
    return preset


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def synthesize(
    preset: str | SyntheticPreset = "smoke",
    *,
    seed: int = 0,
    data_dir: str | os.PathLike | None = None,
    overrides: dict | None = None,
    progress: bool = True,
) -> Path:
    """Generate (or reuse) a synthetic-cape dataset and return its folder.

    Deterministic: the same preset, overrides and seed give identical arrays. ``progress``
    shows a progress bar on stderr.
    """
    from tqdm import tqdm

    from avatarbench.datasets.anny_body import AnnyBody, sample_adult_shapes
    from avatarbench.datasets.cloth import CLOTH_TYPES, GARMENT_KINDS
    from avatarbench.datasets.dressing import LayerOutfit, SimulatedOutfit

    preset = resolve_preset(preset, overrides)
    version = dataset_version(preset, seed)
    root = Path(data_dir) if data_dir is not None else default_data_dir()
    final = root / DATASET_NAME / f"{preset.name}-seed{seed}-{version}"
    if final.exists():
        existing = SyntheticCape(final)
        if existing.manifest["version"] != version:
            raise DatasetError(f"{final}: holds version {existing.manifest['version']}, expected {version}; "
                               "remove it to regenerate")
        return final
    work = final.with_name(f".{final.name}.partial-{os.getpid()}")
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    started = time.perf_counter()
    try:
        body = AnnyBody(preset.topology)
        rng = np.random.default_rng(seed)
        n_subjects = preset.n_train_subjects + preset.n_val_subjects + preset.n_test_subjects
        shapes = sample_adult_shapes(n_subjects, seed=seed, spread=preset.shape_spread)
        atomic_write_bytes(work / "faces.npy", _npy_bytes(body.faces))
        atomic_write_bytes(work / "skinning_weights.npy", _npy_bytes(body.skinning_weights))
        content = hashlib.sha256()
        subjects, frames_stats, sequences, dropped = [], {}, {}, 0
        plan = []
        first_outfit = int(rng.integers(len(preset.cloth_types)))
        n_held_in = preset.n_train_subjects + preset.n_val_subjects
        for s in range(n_subjects):
            # round-robin over cloth types, so every type is worn when subjects allow it
            outfits = [(first_outfit + s * preset.outfits_per_subject + k) % len(preset.cloth_types)
                       for k in range(preset.outfits_per_subject)]
            if preset.test_cloth_types and s >= n_held_in:  # the preset names the test subjects' outfits
                outfits = [preset.cloth_types.index(preset.test_cloth_types[s - n_held_in])]
            for o in sorted(outfits):
                for action in preset.actions:
                    plan.append((s, preset.cloth_types[o], action, float(rng.uniform())))
        bar = tqdm(total=len(plan) * preset.frames_per_action, desc=f"synthetic-cape {preset.name}",
                   unit="frame", disable=not progress, file=sys.stderr)
        dressed: dict[tuple[int, str], object] = {}  # the current subject's outfits
        coarse = None
        if preset.garments == "simulated":
            coarse = body if preset.topology == SIM_TOPOLOGY else AnnyBody(SIM_TOPOLOGY)
        for s, cloth, action, phase in plan:
            sid = f"subject{s:02d}"
            if s >= len(subjects):
                subjects.append({"id": sid, "split": _subject_split(s, preset), "shape": shapes[s].tolist(),
                                 "cloth_types": []})
            if (s, cloth) not in dressed:
                outfit_seed = seed * 1000 + s * 10 + preset.cloth_types.index(cloth)
                if coarse is None:
                    outfit = LayerOutfit(body, shapes[s : s + 1], cloth, seed=outfit_seed)
                else:
                    outfit = SimulatedOutfit(body, coarse, shapes[s : s + 1], cloth, seed=outfit_seed)
                dressed = {k: v for k, v in dressed.items() if k[0] == s}  # one subject at a time
                dressed[(s, cloth)] = outfit
                subjects[s]["cloth_types"].append(cloth)
                subjects[s].setdefault("garment_thinning_steps", {})[cloth] = outfit.thinning_steps
                subjects[s].setdefault("garments", {})[cloth] = [GARMENT_KINDS[g.torso] for g in CLOTH_TYPES[cloth]]
                atomic_write_bytes(work / sid / cloth / GARMENT_LABELS,
                                   _npy_bytes(outfit.garment_labels.astype(np.int8)))
            outfit = dressed[(s, cloth)]
            turns = root_turns(preset, seed, s, action, phase)
            seq = outfit.sequence(action, preset.frames_per_action, cycles=preset.cycles_per_action, phase=phase,
                                  root_turn=turns)
            seq_stats = []
            for t in range(len(seq.pose)):
                clothed = Mesh(seq.v_posed[t], body.faces)
                crossing = int((self_intersecting_vertices(clothed) & ~outfit.crossing_at_rest).sum())
                keep = crossing <= preset.max_self_intersecting_share * body.n_vertices
                seq_stats.append({"index": t, "self_intersecting_vertices": crossing, "kept": bool(keep)})
                if not keep:
                    dropped += 1
                    bar.update(1)
                    continue
                arrays = {
                    "v_posed": seq.v_posed[t].astype(np.float32), "v_body": seq.v_body[t].astype(np.float32),
                    "v_cano": seq.v_cano[t].astype(np.float32), "pose": seq.pose[t].astype(np.float32),
                    "transl": seq.transl[t].astype(np.float32),
                    "bone_transforms": seq.bone_transforms[t].astype(np.float32),
                    "joints": seq.joints[t].astype(np.float32),
                }
                _hash_frame(content, arrays)
                atomic_write_bytes(work / sid / cloth / action / f"{t:04d}.npz", _npz_bytes(**arrays))
                bar.update(1)
            frames_stats.setdefault(sid, {}).setdefault(cloth, {})[action] = seq_stats
            sequences.setdefault(sid, {}).setdefault(cloth, {})[action] = {"fps": seq.fps, "simulation": seq.simulation}
        bar.close()
        manifest = {
            "dataset": DATASET_NAME, "version": version, "generator_version": GENERATOR_VERSION,
            "content_sha256": content.hexdigest(), "seed": seed, "preset": dataclasses.asdict(preset),
            "body_model": {"name": "anny", "topology": preset.topology, "n_vertices": body.n_vertices,
                           "shape": "phenotype (gender, age, muscle, weight, height, proportions)"},
            "faces": "faces.npy", "skinning_weights": "skinning_weights.npy", "units": "metres, Y up, facing +Z",
            "subjects": subjects,
            "splits": {
                "train_subjects": [x["id"] for x in subjects if x["split"] == "train"],
                "val_subjects": [x["id"] for x in subjects if x["split"] == "val"],
                "test_subjects": [x["id"] for x in subjects if x["split"] == "test"],
                "finetune_actions": list(preset.finetune_actions),
                "test_actions": [a for a in preset.actions if a not in preset.finetune_actions],
                "interpolation": {"every": preset.interpolation_every, "offset": preset.interpolation_offset},
            },
            "made_with": made_with(),
            "garments": preset.garments, "frames": frames_stats, "sequences": sequences, "dropped_frames": dropped,
            "build_seconds": round(time.perf_counter() - started, 2),
        }
        atomic_write_bytes(work / "manifest.json", json.dumps(manifest, indent=1).encode())
        from avatarbench.datasets.stats import dataset_stats

        manifest["stats"] = dataset_stats(SyntheticCape(work))
        manifest["build_seconds"] = round(time.perf_counter() - started, 2)
        atomic_write_bytes(work / "manifest.json", json.dumps(manifest, indent=1).encode())
        os.replace(work, final)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return final


def _subject_split(index: int, preset: SyntheticPreset) -> str:
    if index < preset.n_train_subjects:
        return "train"
    return "val" if index < preset.n_train_subjects + preset.n_val_subjects else "test"


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


@dataclass
class SyntheticCape(Dataset):
    """A generated dataset on disk: its manifest, splits and frames."""

    name: ClassVar[str] = DATASET_NAME
    path: Path
    manifest: dict = field(init=False)
    faces: np.ndarray = field(init=False)
    split_protocol: SplitProtocol = field(init=False)

    def __post_init__(self):
        self.path = Path(self.path)
        mpath = self.path / "manifest.json"
        if not mpath.is_file():
            raise DatasetError(f"{self.path}: not a synthetic-cape dataset (no manifest.json)")
        try:
            self.manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{mpath}: corrupt manifest ({exc})") from exc
        if self.manifest.get("dataset") != DATASET_NAME:
            raise DatasetError(f"{mpath}: dataset is {self.manifest.get('dataset')!r}, not {DATASET_NAME!r}")
        if self.manifest.get("generator_version") != GENERATOR_VERSION:
            raise DatasetError(f"{mpath}: made by generator version {self.manifest.get('generator_version')}, "
                               f"this avatarbench reads version {GENERATOR_VERSION}; regenerate it")
        self.faces = np.load(self.path / self.manifest["faces"], allow_pickle=False)
        sp = self.manifest["splits"]
        self.split_protocol = SplitProtocol(
            tuple(sp["train_subjects"]), tuple(sp["test_subjects"]), tuple(sp["finetune_actions"]),
            tuple(sp["test_actions"]), sp["interpolation"]["every"], sp["interpolation"]["offset"],
            val_subjects=tuple(sp.get("val_subjects", ())))

    @property
    def version(self) -> str:
        """The dataset version (hash of the generator version and parameters)."""
        return self.manifest["version"]

    @property
    def content_sha256(self) -> str:
        """sha256 of every frame's arrays, as the manifest records it (`frames_content_sha256`
        recomputes it from the files)."""
        return self.manifest["content_sha256"]

    @property
    def made_with(self) -> dict:
        """The package versions, Python, CPU and torch settings the data were generated with
        (empty for data generated before they were recorded)."""
        return dict(self.manifest.get("made_with") or {})

    @cached_property
    def skinning_weights(self) -> np.ndarray:
        return np.load(self.path / self.manifest["skinning_weights"], allow_pickle=False)

    @property
    def splits(self) -> dict:
        return self.manifest["splits"]

    def subject(self, subject_id: str) -> dict:
        for s in self.manifest["subjects"]:
            if s["id"] == subject_id:
                return s
        raise DatasetError(f"{self.path}: no subject {subject_id!r}")

    def frame_refs(self, subject: str | None = None) -> Iterator[FrameRef]:
        """Every kept frame, in a fixed order (subject, cloth, action, index)."""
        for sid, cloths in self.manifest["frames"].items():
            if subject is not None and sid != subject:
                continue
            for cloth, actions in cloths.items():
                for action, stats in actions.items():
                    for st in stats:
                        if st["kept"]:
                            yield FrameRef(sid, cloth, action, st["index"])

    @cached_property
    def body_model(self):
        """Anny on the dataset's topology (`avatarbench.datasets.anny_body.AnnyBody`)."""
        from avatarbench.datasets.anny_body import AnnyBody

        return AnnyBody(self.manifest["body_model"]["topology"])

    def subject_body(self, subject: str):
        return self.body_model, torch.tensor([self.subject(subject)["shape"]], dtype=torch.float64)

    def cloth_types(self, subject: str) -> list[str]:
        return list(self.subject(subject)["cloth_types"])

    def locator(self) -> dict:
        return {"name": self.name, "path": str(self.path)}

    def garment_labels(self, subject: str, cloth_type: str) -> tuple[np.ndarray, list[str]]:
        """(V,) int8 garment index per vertex (-1 bare) and the garments' names, for one
        subject in one cloth type."""
        path = self.path / subject / cloth_type / GARMENT_LABELS
        if not path.is_file():
            raise DatasetError(f"{path}: no garment labels")
        return np.load(path, allow_pickle=False), self.subject(subject)["garments"][cloth_type]

    def load(self, ref: FrameRef) -> Frame:
        path = self.path / ref.subject / ref.cloth_type / ref.action / f"{ref.index:04d}.npz"
        return load_frame_npz(path, self.faces, subject=ref.subject, cloth_type=ref.cloth_type,
                              action=ref.action, index=ref.index)
