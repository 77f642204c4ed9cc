"""The keypoint store: one format for 2D hand keypoints, whatever detector produced them.

On disk, inside a session folder::

    SESSION/keypoints/<backend>.npz    keypoints (F, 2, 21, 3) float32, positions (F,) int64
    SESSION/keypoints/<backend>.json   backend, settings, counts, per-frame reasons, format version

``keypoints[f, h, k] = (x, y, confidence)``: x (column) and y (row) in pixels of the session's
registered 512x424 frame (origin at the top-left pixel centre), confidence in 0..1. Hands are
``(left, right)`` = the person's real left and right hand; keypoints in the 21-point
OpenPose/MediaPipe order. A missing keypoint is ``x = y = NaN`` with confidence 0 (never 0, 0).

A store is never silently replaced: writing a backend that already has a store moves the old pair
into ``SESSION/keypoints/replaced/`` first.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
import zipfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from handtraj.kernels.hand_model import HAND_NAMES, NUM_KEYPOINTS
# defined in keypoint_set so the OpenPose reader and the colour mapping need not import the store; part of its API
from handtraj.tensorpipe.keypoints.keypoint_set import (  # noqa: F401
    KeypointSet, KeypointStoreError, empty_keypoints, normalize_missing, valid_mask,
)
from handtraj.tensorpipe.keypoints.openpose_json import OpenPoseJsonConfig, read_openpose_folder

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
STORE_FOLDER = "keypoints"
_BACKEND_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def _check_shape(keypoints: np.ndarray, positions: np.ndarray) -> None:
    if keypoints.ndim != 4 or keypoints.shape[1:] != (2, NUM_KEYPOINTS, 3):
        raise ValueError(f"keypoints must have shape (F, 2, {NUM_KEYPOINTS}, 3), got {keypoints.shape}")
    if positions.shape != (keypoints.shape[0],):
        raise ValueError(f"positions must have shape ({keypoints.shape[0]},), got {positions.shape}")


def summarize(keypoints: np.ndarray, reasons: Mapping[int, Sequence[str]] | None = None) -> dict[str, Any]:
    """Counts for the store's JSON: frames, hands present per side, frames with reasons."""
    present = valid_mask(keypoints).any(axis=-1)  # (F, 2)
    counts: dict[str, Any] = {"frames": int(keypoints.shape[0])}
    for h, name in enumerate(HAND_NAMES):
        counts[f"{name}_detected"] = int(present[:, h].sum())
    counts["both_detected"] = int(present.all(axis=1).sum())
    counts["frames_with_reasons"] = len(reasons or {})
    return counts


def store_paths(session_dir: str | Path, backend: str) -> tuple[Path, Path]:
    """``(npz, json)`` paths of ``backend``'s store in a session folder."""
    if not _BACKEND_NAME.match(backend):
        raise ValueError(f"backend name {backend!r} must be letters, digits, '_', '-' or '.'")
    folder = Path(session_dir) / STORE_FOLDER
    return folder / f"{backend}.npz", folder / f"{backend}.json"


def _to_jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def write_keypoints(
    session_dir: str | Path,
    keypoints: np.ndarray,
    positions: Sequence[int] | np.ndarray,
    backend: str,
    settings: Mapping[str, Any],
    reasons: Mapping[int, Sequence[str]] | None = None,
    counts: Mapping[str, Any] | None = None,
) -> Path:
    """Write a keypoint store into ``SESSION/keypoints/``.

    Args:
        session_dir: the session folder (the store goes into its ``keypoints/`` sub-folder).
        keypoints: ``(F, 2, 21, 3)`` x, y registered-frame pixels, confidence; (left, right).
            Non-finite values or confidence <= 0 are stored as missing (NaN, NaN, 0).
        positions: ``(F,)`` session positions the rows belong to (unique).
        backend: detector name; the file stem.
        settings: the settings that produced the keypoints (JSON-serialisable).
        reasons: session position -> list of human-readable reasons for missing hands.
        counts: extra summary numbers merged over the computed ones (e.g. swaps corrected).

    Returns:
        Path of the written ``.npz``. An existing store of the same backend is moved to
        ``keypoints/replaced/<backend>-<UTC time>.{npz,json}`` first, never overwritten.
    """
    array = np.asarray(keypoints.detach().cpu().numpy() if isinstance(keypoints, torch.Tensor) else keypoints)
    positions = np.asarray(positions, dtype=np.int64).reshape(-1)
    _check_shape(array, positions)
    if np.unique(positions).size != positions.size:
        raise ValueError("positions must be unique")
    array = normalize_missing(array)
    npz_path, json_path = store_paths(session_dir, backend)
    npz_path.parent.mkdir(parents=True, exist_ok=True)

    if npz_path.exists() or json_path.exists():
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        replaced = npz_path.parent / "replaced"
        replaced.mkdir(exist_ok=True)
        for old in (npz_path, json_path):
            if old.exists():
                target = replaced / f"{backend}-{stamp}{old.suffix}"
                n = 1
                while target.exists():
                    target = replaced / f"{backend}-{stamp}-{n}{old.suffix}"
                    n += 1
                os.replace(old, target)
                log.info("kept the previous %s as %s", old, target)

    reasons = {int(k): [str(r) for r in v] for k, v in (reasons or {}).items()}
    summary = summarize(array, reasons)
    summary.update(_to_jsonable(dict(counts or {})))
    meta = {
        "format_version": FORMAT_VERSION,
        "backend": backend,
        "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "coordinates": "registered-frame pixels (x = column, y = row), confidence",
        "hands": list(HAND_NAMES),
        "settings": _to_jsonable(dict(settings)),
        "counts": summary,
        "reasons": {str(k): v for k, v in sorted(reasons.items())},
    }
    # Write to temporary names, then rename: a crash never leaves half a store.
    tmp_npz = npz_path.with_name(npz_path.stem + ".tmp.npz")
    tmp_json = json_path.with_name(json_path.stem + ".tmp.json")
    np.savez_compressed(tmp_npz, keypoints=array, positions=positions, format_version=np.int64(FORMAT_VERSION))
    tmp_json.write_text(json.dumps(meta, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp_npz, npz_path)
    os.replace(tmp_json, json_path)
    return npz_path


def _read_store(npz_path: Path) -> KeypointSet:
    json_path = npz_path.with_suffix(".json")
    try:
        with np.load(npz_path, allow_pickle=False) as data:
            raw_keypoints, raw_positions = data["keypoints"], data["positions"]
            if raw_keypoints.dtype.kind not in "fiu" or raw_positions.dtype.kind not in "iu":
                raise ValueError(f"keypoints must be numbers and positions integers, got {raw_keypoints.dtype} "
                                 f"and {raw_positions.dtype}")
            keypoints = np.asarray(raw_keypoints, dtype=np.float32)
            positions = np.asarray(raw_positions, dtype=np.int64)
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, MemoryError, OverflowError,
            NotImplementedError) as exc:  # NotImplementedError: a zip compression numpy cannot read
        raise KeypointStoreError(f"{npz_path}: not a readable keypoint store ({str(exc)[:200]})") from None
    try:
        _check_shape(keypoints, positions)
        if positions.size and (positions.min() < 0 or len(np.unique(positions)) != len(positions)):
            raise ValueError("positions must be unique non-negative session positions")
    except ValueError as exc:
        raise KeypointStoreError(f"{npz_path}: {exc}") from None
    meta: Any = {}
    if json_path.is_file():
        try:
            meta = json.loads(json_path.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as exc:
            raise KeypointStoreError(f"{json_path}: not readable JSON ({str(exc)[:200]})") from None
    else:
        log.warning("%s has no %s beside it; backend and settings unknown", npz_path, json_path.name)
    try:
        reasons, settings, counts, backend = _parse_meta(meta, npz_path.stem)
    except (TypeError, ValueError, OverflowError) as exc:
        raise KeypointStoreError(f"{json_path}: {exc}") from None
    return KeypointSet(
        positions=positions,
        keypoints=torch.from_numpy(keypoints),
        backend=backend,
        settings=settings,
        reasons=reasons,
        counts=counts,
        source=npz_path,
    )


def _parse_meta(meta: Any, default_backend: str) -> tuple[dict[int, list[str]], dict, dict, str]:
    """The store's JSON: reasons (position -> texts), settings, counts, backend; refuses other types."""
    if not isinstance(meta, dict):
        raise ValueError("the store's metadata must be a JSON object")
    raw_reasons, settings, counts = meta.get("reasons", {}), meta.get("settings", {}), meta.get("counts", {})
    backend = meta.get("backend", default_backend)
    if not isinstance(raw_reasons, dict) or not all(isinstance(v, list) for v in raw_reasons.values()):
        raise ValueError("reasons must map frame positions to lists of texts")
    if not all(k.isdigit() and len(k) < 19 for k in raw_reasons):
        raise ValueError("reasons must be keyed by non-negative frame positions")
    if not isinstance(settings, dict) or not isinstance(counts, dict):
        raise ValueError("settings and counts must be JSON objects")
    if not isinstance(backend, str):
        raise ValueError(f"backend must be text, got {backend!r}")
    reasons = {int(k): [str(text) for text in v] for k, v in raw_reasons.items()}
    return reasons, dict(settings), dict(counts), backend


def list_stores(session_dir: str | Path) -> list[Path]:
    """The ``.npz`` stores of a session, newest first."""
    folder = Path(session_dir) / STORE_FOLDER
    if not folder.is_dir():
        return []
    stores = [p for p in folder.glob("*.npz") if not p.name.endswith(".tmp.npz")]
    return sorted(stores, key=lambda p: p.stat().st_mtime, reverse=True)


def _looks_like_openpose_folder(folder: Path) -> bool:
    return next(folder.rglob("*_keypoints.json"), None) is not None


def load_keypoints(path: str | Path, session: Any = None, allocate: Any = None) -> KeypointSet:
    """Load 2D keypoints as a :class:`KeypointSet` (``keypoints`` is a ``(F, 2, 21, 3)`` tensor).

    Args:
        path: one of
            - a store file (``<backend>.npz`` or its ``.json``);
            - a session folder (its newest store) or its ``keypoints/`` folder;
            - a folder of OpenPose ``*_keypoints.json`` files (read with the default
              :class:`~handtraj.tensorpipe.keypoints.openpose_json.OpenPoseJsonConfig`, matched to
              ``session``'s frames by the frame number in the file names).
        session: a ``Session`` or session folder; needed to match an OpenPose folder to frames
            (without it, file frame numbers are taken as session positions).
        allocate: for an OpenPose folder, where its keypoints go (see
            :func:`~handtraj.tensorpipe.keypoints.openpose_json.read_openpose_folder`; ``process``
            passes its working spool's, and ``keypoints`` is then a file-backed ``DiskRows``).

    Raises:
        KeypointStoreError: nothing readable at ``path``.
    """
    path = Path(path)
    if path.is_file():
        if path.suffix == ".json" and path.with_suffix(".npz").is_file():
            path = path.with_suffix(".npz")
        if path.suffix != ".npz":
            raise KeypointStoreError(f"{path}: not a keypoint store (.npz/.json pair)")
        return _read_store(path)
    if not path.is_dir():
        raise KeypointStoreError(f"{path} does not exist")
    if (path / "session.json").is_file():
        stores = list_stores(path)
        if not stores:
            raise KeypointStoreError(
                f"session {path} has no keypoint store in {path / STORE_FOLDER}; run `tensorpipe detect {path}` first"
            )
        return _read_store(stores[0])
    if path.name == STORE_FOLDER and (path.parent / "session.json").is_file():
        return load_keypoints(path.parent, session, allocate)
    if _looks_like_openpose_folder(path):
        result = read_openpose_folder(path, session=session, config=OpenPoseJsonConfig(), allocate=allocate)
        return result.to_keypoint_set()
    raise KeypointStoreError(
        f"{path}: neither a keypoint store, a session folder nor a folder of OpenPose *_keypoints.json files"
    )
