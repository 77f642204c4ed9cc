"""One session's work in a worker: detect (optional), process, evaluate (optional), stamp.

:func:`run_job` never raises for a session's own problems: whatever goes wrong becomes a
``failed`` result with the reason, so one bad recording does not stop a batch of hundreds.
"""

from __future__ import annotations

import time
import traceback
import warnings
from pathlib import Path
from typing import Any

from handtraj.tensorpipe.evaluate.evaluation import evaluate_output
from handtraj.tensorpipe.keypoints.detect import detect_session, load_detect_config
from handtraj.tensorpipe.process.outputs import is_process_output
from handtraj.tensorpipe.process.pipeline import ProcessWarning, run_process

from .plan import Job, read_stamp, write_stamp

HANDS = ("left", "right")


def _failed(job: Job, reason: str, started: float) -> dict[str, Any]:
    return {"name": job.name, "session": job.session, "status": "failed", "reason": reason,
            "time_s": time.perf_counter() - started, "frames": None, "hands": {}, "evaluated": False, "warnings": 0}


def _resolve(session: Path, value: str | None) -> Path | None:
    if value is None:
        return None
    path = Path(value).expanduser()
    return path if path.is_absolute() else session / path


def _may_write(job: Job) -> tuple[bool, str | None]:
    """(force, problem): batch replaces only folders it wrote itself (it left a stamp beside them)."""
    out = Path(job.out_dir)
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return False, None
    if read_stamp(job) is not None:
        return True, None
    if is_process_output(out):
        return False, None
    return False, f"{out} exists and holds data batch did not write; move it or choose another --out"


def _hand_rows(metadata: dict[str, Any], metrics: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    hands: dict[str, dict[str, Any]] = {}
    counts = metadata.get("counts", {})
    for hand in HANDS:
        c = counts.get(hand, {})
        row: dict[str, Any] = {"valid_fraction": c.get("valid_fraction"), "samples": c.get("samples"),
                               "frames_detected": c.get("frames_detected")}
        m = ((metrics or {}).get("hands") or {}).get(hand)
        if isinstance(m, dict):
            row["position_rmse_mm"] = (m.get("position") or {}).get("rmse_mm")
            row["position_p95_mm"] = (m.get("position") or {}).get("p95_mm")
            row["orientation_mean_deg"] = ((m.get("orientation") or {}).get("offset_removed") or {}).get("mean_deg")
        hands[hand] = row
    return hands


def run_job(job: Job) -> dict[str, Any]:
    """Process one session as ``tensorpipe process`` does (with detect / evaluate as the settings ask).

    Writes ``OUT/<name>/`` and the stamp ``OUT/<name>.batch.json``.

    Returns:
        The result row: ``name``, ``session``, ``status`` (``ok`` / ``failed``), ``reason``,
        ``time_s`` (wall seconds of this session), ``frames``, ``hands`` (per hand
        ``valid_fraction``, ``samples``, ``frames_detected`` and, when evaluated,
        ``position_rmse_mm``, ``position_p95_mm``, ``orientation_mean_deg``), ``evaluated``,
        ``warnings`` (count).
    """
    started = time.perf_counter()
    if job.problem:
        return _failed(job, job.problem, started)
    settings = job.settings
    session = Path(job.session)
    force, problem = _may_write(job)
    if problem:
        return _failed(job, problem, started)
    try:
        write_stamp(job, "running")
    except OSError as exc:
        return _failed(job, f"cannot write {job.stamp_path}: {exc}", started)
    try:
        result = _run(job, session, settings, force, started)
    except Exception as exc:  # noqa: BLE001 - any failure of one session is reported, the batch goes on
        reason = str(exc) or type(exc).__name__
        if not isinstance(exc, (ValueError, OSError, KeyError, ImportError)):
            # unexpected: keep where it happened, the message alone would not be enough to fix it
            frame = traceback.extract_tb(exc.__traceback__)[-1]
            reason = f"{type(exc).__name__}: {reason} ({Path(frame.filename).name}:{frame.lineno})"
        result = _failed(job, reason, started)
        try:
            write_stamp(job, "failed", result)
        except OSError:
            pass
        return result
    write_stamp(job, "ok", result)
    return result


def _run(job: Job, session: Path, settings: dict[str, Any], force: bool, started: float) -> dict[str, Any]:
    import torch


    torch.set_num_threads(max(1, int(settings.get("threads") or 1)))
    keypoints = _resolve(session, settings.get("keypoints"))
    if settings.get("detect"):
        config = load_detect_config(settings.get("detect_config"), {"backend": settings["detect"]})
        # openpose-json reads the folder --keypoints names into a store, as `detect --json` does
        json_folder = keypoints if settings["detect"] == "openpose-json" else None
        summary = detect_session(session, config, json_folder=json_folder, show_progress=False)
        keypoints = summary.store
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ProcessWarning)  # listed in metadata.json's warnings
        processed = run_process(session, job.out_dir, keypoints=keypoints, lifting=settings.get("lifting", "itp"),
                                config=settings.get("config"), device=settings.get("device", "cpu"),
                                preset=settings.get("preset"), force=force, progress=False,
                                command=f"tensorpipe batch ({job.name})", keep_arrays=False)
    metadata = processed.metadata
    metrics = None
    reason = None
    if settings.get("evaluate"):
        truth = _resolve(session, settings.get("truth"))
        if truth is not None and truth.is_file():
            metrics = evaluate_output(job.out_dir, truth, plots_dir=None if settings.get("plots") else False,
                                      config_path=settings.get("evaluate_config"))
        else:
            reason = f"no ground truth at {truth}; not evaluated"
    return {"name": job.name, "session": job.session, "status": "ok", "reason": reason,
            "time_s": time.perf_counter() - started, "frames": metadata["counts"]["frames"],
            "hands": _hand_rows(metadata, metrics), "evaluated": metrics is not None,
            "warnings": len(processed.warnings)}
