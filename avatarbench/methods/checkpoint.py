"""Prepared states on disk that are safe to share: weights only, and checked against a hash.

A results store's ``checkpoints/`` folder may sit on a filesystem that a whole lab writes to
(docs/scale-out.md). Two rules keep a file there from doing more than hold weights:

- **Weights only.** A state is written only when it holds tensors, plain numbers, strings,
  ``None`` and dicts / lists / tuples of them (`check_weights_only` names the first key that is
  anything else), and it is read with ``torch.load(weights_only=True)``, which refuses any
  pickled callable instead of running it.
- **Hash-checked.** Every checkpoint ``X.pt`` is written with ``X.pt.sha256`` beside it (the
  hex digest of its bytes), both atomically. `load_checkpoint` reads a file only when its digest
  matches; a missing digest, a mismatch (a truncated or replaced file) or a refused file is a
  `CheckpointWarning` and ``None``, so the caller trains again and overwrites it.

The hash detects damage and replacement by someone who cannot also write the digest; the
weights-only load is what stops code from running when they can.
"""
from __future__ import annotations

import hashlib
import io
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any

DIGEST_SUFFIX = ".sha256"

# what torch's weights-only unpickler rebuilds without importing anything
_PLAIN = (bool, int, float, complex, str, bytes, type(None))


class CheckpointError(ValueError):
    """A prepared state that cannot be written or read as weights only."""


class CheckpointWarning(UserWarning):
    """A checkpoint that was not loaded (missing digest, mismatch, refused content): retrained."""


def check_weights_only(state: Any, where: str = "state") -> None:
    """Raise `CheckpointError` naming the first part of ``state`` that a weights-only load
    would refuse: anything but tensors, ``bool``/``int``/``float``/``complex``/``str``/``bytes``,
    ``None``, and dicts (``OrderedDict`` included), lists and tuples of them. A numpy array is
    refused too: store ``torch.from_numpy(a)``."""
    import torch

    if isinstance(state, torch.Tensor):
        if state.layout != torch.strided:
            raise CheckpointError(f"{where} is a {state.layout} tensor; store a dense (strided) one")
        return
    # exact types: numpy's float64 and bool_ subclass Python's but pickle as numpy scalars
    if type(state) in _PLAIN:
        return
    if type(state) in (dict, OrderedDict):
        for key, value in state.items():
            if type(key) not in _PLAIN:
                raise CheckpointError(f"{where} has a key of type {type(key).__module__}.{type(key).__qualname__}")
            check_weights_only(value, f"{where}[{key!r}]")
        return
    if type(state) in (list, tuple):
        for i, value in enumerate(state):
            check_weights_only(value, f"{where}[{i}]")
        return
    kind = f"{type(state).__module__}.{type(state).__qualname__}"
    hint = ("; store torch.from_numpy(...) (an array) or float(...) (a scalar) instead"
            if type(state).__module__.startswith("numpy") else "")
    raise CheckpointError(f"{where} is a {kind}, which a weights-only checkpoint cannot hold{hint}")


def state_to_bytes(state: Any) -> bytes:
    """The bytes of a weights-only checkpoint of ``state`` (`check_weights_only` first)."""
    import torch

    check_weights_only(state)
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def state_from_bytes(data: bytes, map_location: Any = None, source: str = "checkpoint") -> Any:
    """Read a checkpoint's bytes with ``torch.load(weights_only=True)``; a file that holds
    anything else (a pickled callable, a numpy array) or is not a torch file raises
    `CheckpointError` naming ``source``."""
    import pickle

    import torch

    try:
        return torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError, KeyError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{source} was refused by the weights-only loader: {first}") from exc


def digest_path(path: str | Path) -> Path:
    """Where the sha256 of checkpoint ``path`` is kept: ``path`` plus ``.sha256``."""
    path = Path(path)
    return path.with_name(path.name + DIGEST_SUFFIX)


def save_checkpoint(path: str | Path, state: Any) -> str:
    """Write ``state`` to ``path`` as a weights-only checkpoint and its sha256 beside it, each
    through a temporary file and a rename; returns the hex digest. Raises `CheckpointError`
    (nothing written) when the state holds anything but weights (`check_weights_only`)."""
    from avatarbench.geometry import atomic_write_bytes

    data = state_to_bytes(state)
    digest = hashlib.sha256(data).hexdigest()
    # the digest goes first: a crash between the two leaves a digest that the old (or missing)
    # file does not match, which is a retrain, never a load of an unchecked file
    atomic_write_bytes(digest_path(path), (digest + "\n").encode())
    atomic_write_bytes(path, data)
    return digest


def load_checkpoint(path: str | Path, map_location: Any = None) -> Any | None:
    """The state in checkpoint ``path``, or ``None`` when there is none to trust.

    ``None`` without a warning when ``path`` does not exist. ``None`` with a `CheckpointWarning`
    that says why when its ``.sha256`` is missing or does not match the file's bytes (a
    truncated, replaced or pre-digest file), or when the weights-only loader refuses it: the
    caller trains again and `save_checkpoint` overwrites both files."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        data = path.read_bytes()
        recorded = digest_path(path).read_text().split()
    except FileNotFoundError:
        warnings.warn(f"checkpoint {path} has no {digest_path(path).name} beside it (written before digests "
                      f"were recorded, or not by avatarbench): training again", CheckpointWarning, stacklevel=2)
        return None
    actual = hashlib.sha256(data).hexdigest()
    if not recorded or recorded[0] != actual:
        warnings.warn(f"checkpoint {path} does not match its recorded sha256 (truncated or replaced): "
                      f"training again", CheckpointWarning, stacklevel=2)
        return None
    try:
        return state_from_bytes(data, map_location=map_location, source=f"checkpoint {path}")
    except CheckpointError as exc:
        warnings.warn(f"{exc}: training again", CheckpointWarning, stacklevel=2)
        return None
