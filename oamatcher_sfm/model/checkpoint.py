"""Checkpoints that carry their architecture and load without running pickled code.

File layout (``torch.save`` of a plain dict, read with ``weights_only=True``):

- ``format``: ``"oamatcher"``; ``version``: :data:`FORMAT_VERSION`.
- ``config``: ``OAMatcherConfig.to_dict()``.
- ``state_dict``: name -> tensor (float32, or float16 with ``half=True``).
- ``sha256``: hex digest over the sorted (name, dtype, shape, bytes) of the
  tensors, so a file edited after saving is refused.
- ``extra``: user data (numbers, strings, tensors, lists, dicts), e.g. the
  training step.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pickle
from pathlib import Path
from typing import Any

import torch

from ..errors import CheckpointError, DiskFullError, disk_full
from .config import OAMatcherConfig
from .oamatcher import OAMatcher

FORMAT = "oamatcher"
FORMAT_VERSION = 1

_TRAINING_STATE = "oamatcher-sfm-train/1"  # a run's last.pt (train/trainer.py)


def tensor_digest(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 hex digest over the names, dtypes, shapes and bytes of the tensors."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous().reshape(-1)
        h.update(f"{name}|{t.dtype}|{tuple(state_dict[name].shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(
    path: str | Path,
    model: OAMatcher,
    extra: dict[str, Any] | None = None,
    half: bool = False,
) -> Path:
    """Write ``model`` with its config to ``path`` (atomically); returns the path.

    ``half`` stores the floating tensors in float16 (half the size); loading
    casts them back to float32.
    """
    path = Path(path)
    state = {}
    for name, t in model.state_dict().items():
        t = t.detach().cpu().clone()
        if half and t.is_floating_point():
            t = t.half()
        state[name] = t
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config": model.conf.to_dict(),
        "state_dict": state,
        "sha256": tensor_digest(state),
        "extra": dict(extra or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    save_whole(payload, path)
    return path


def save_whole(obj: Any, path: Path) -> None:
    """``torch.save(obj)`` to ``path`` whole or not at all: into ``path.tmp``, then
    renamed over ``path``; however it fails, the temporary file is removed and
    the file at ``path`` kept.

    Raises:
        DiskFullError: the disk (or the quota) is full, named for ``path``.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        # into a file object: given a name, torch says of a full disk only
        # "unexpected pos"; Python's file raises the OSError with its errno
        with open(tmp, "wb") as f:
            torch.save(obj, f)
        os.replace(tmp, path)
    except BaseException as err:
        if disk_full(err):
            raise DiskFullError(path) from err
        raise
    finally:
        tmp.unlink(missing_ok=True)


def _first_difference(a: dict, b: dict, prefix: str = "") -> str | None:
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            found = _first_difference(va, vb, f"{prefix}{key}.")
            if found:
                return found
        elif (list(va) if isinstance(va, tuple | list) else va) != (
            list(vb) if isinstance(vb, tuple | list) else vb
        ):
            return f"{prefix}{key} ({va!r} in the file, {vb!r} expected)"
    return None


def _read(path: Path) -> dict[str, Any]:
    if path.is_dir():
        raise CheckpointError(
            f"checkpoint {path} is a folder; pass the path of the .pt file in it "
            "(a training run's is model.pt)"
        )
    if not path.is_file():
        raise CheckpointError(
            f"checkpoint {path} does not exist; pass the path of a .pt file saved "
            "by save_checkpoint (or weights='random' for an untrained model)"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # zip/pickle errors differ by torch version
        raise CheckpointError(_unloadable(path, exc)) from exc
    if isinstance(payload, dict) and payload.get("format") == _TRAINING_STATE:
        raise CheckpointError(
            f"checkpoint {path} is the resume state of a training run, not model "
            f"weights; pass {path.with_name('model.pt')}, written beside it at the "
            "same step"
        )
    bare = bare_weights(payload)
    if bare is not None:
        raise CheckpointError(_bare_message(path, bare))
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(
            f"checkpoint {path} is not an OAMatcher checkpoint (no format tag); "
            "save it with oamatcher_sfm.model.checkpoint.save_checkpoint"
        )
    if payload.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {payload.get('version')}, this "
            f"code reads version {FORMAT_VERSION}; use the matching oamatcher-sfm"
        )
    return payload


def _unloadable(path: Path, exc: Exception) -> str:
    """Why torch could not load ``path`` (``exc``), in one sentence."""
    if isinstance(exc, pickle.UnpicklingError) and "Weights only" in str(exc):
        return (
            f"checkpoint {path} holds pickled Python objects (such as a whole model "
            "saved with torch.save(model), or a trainer's state), which are not "
            "loaded since they could run code; save the model with "
            "oamatcher_sfm.model.checkpoint.save_checkpoint"
        )
    return (
        f"checkpoint {path} is truncated, corrupt or not a torch file "
        f"({type(exc).__name__}); copy it again or re-save it"
    )


# the modules of OAMatcher, the first part of its weights' names
OAMATCHER_MODULES = ("backbone", "eitm", "oatm", "mrb")


def bare_weights(payload: object) -> dict[str, torch.Tensor] | None:
    """The tensors of a file that holds only weights (a state_dict, as given or
    under "state_dict" or "model", as trainers save them), None for any other."""
    if not isinstance(payload, dict) or "format" in payload:
        return None
    for state in (payload, payload.get("state_dict"), payload.get("model")):
        if isinstance(state, dict) and state:
            if all(isinstance(t, torch.Tensor) for t in state.values()):
                return state
    return None


def _bare_message(path: Path, state: dict[str, torch.Tensor]) -> str:
    """Why a file of `bare_weights` ``state`` is refused, and what to do."""
    names = [str(name).removeprefix("model.") for name in state]
    if all(name.split(".")[0] in OAMATCHER_MODULES for name in names):
        return (
            f"checkpoint {path} holds OAMatcher weights without their architecture "
            "(a bare state_dict); load them into the OAMatcher they are of, e.g. "
            "m = OAMatcher(preset('paper')); m.load_state_dict(weights), then pass "
            "Matcher(model=m) or save them with save_checkpoint('model.pt', m)"
        )
    return (
        f"checkpoint {path} holds the weights of another network (tensors such "
        f"as {names[0]!r}), not OAMatcher's; pass an OAMatcher checkpoint"
    )


def load_checkpoint(
    path: str | Path,
    map_location: str | torch.device = "cpu",
    expected: OAMatcherConfig | None = None,
) -> tuple[OAMatcher, dict[str, Any]]:
    """Build the model stored in ``path`` and load its weights.

    ``expected``: when given, the stored config must equal it. Returns the
    model (eval mode, float32, on ``map_location``) and ``meta`` with
    ``config`` (:class:`OAMatcherConfig`), ``version``, ``sha256``, ``extra``.
    Raises :class:`CheckpointError` naming the file and the offending key.
    """
    path = Path(path)
    payload = _read(path)
    state = payload.get("state_dict")
    if not isinstance(state, dict) or tensor_digest(state) != payload.get("sha256"):
        raise CheckpointError(
            f"checkpoint {path} fails its sha256 check (the tensors were changed "
            "after saving); use an untouched copy"
        )
    try:
        conf = OAMatcherConfig.from_dict(payload["config"])
    except (KeyError, TypeError, AttributeError) as exc:  # AttributeError: no dict
        raise CheckpointError(
            f"checkpoint {path} has a config this code does not know: {exc}; "
            "use the oamatcher-sfm version that wrote it"
        ) from exc
    if expected is not None:
        diff = _first_difference(payload["config"], dataclasses.asdict(expected))
        if diff:
            raise CheckpointError(
                f"checkpoint {path} was trained with a different config at {diff}; "
                "pick the matching preset or drop the expected config"
            )
    model = OAMatcher(conf)
    own = model.state_dict()
    for key in sorted(set(own) | set(state)):
        if key not in state:
            problem = "is missing from the file"
        elif key not in own:
            problem = "is in the file but not in the model"
        elif tuple(state[key].shape) != tuple(own[key].shape):
            problem = (
                f"has shape {tuple(state[key].shape)} in the file, "
                f"{tuple(own[key].shape)} in the model"
            )
        else:
            continue
        raise CheckpointError(
            f"checkpoint {path} does not fit its config: weight '{key}' {problem}; "
            "the file was written by a different architecture, re-save it"
        )
    cast = {
        k: v.to(own[k].dtype) if v.is_floating_point() else v for k, v in state.items()
    }
    model.load_state_dict(cast, strict=True)
    model.to(map_location).eval()
    meta = {
        "config": conf,
        "version": payload["version"],
        "sha256": payload["sha256"],
        "extra": payload.get("extra", {}),
    }
    return model, meta
