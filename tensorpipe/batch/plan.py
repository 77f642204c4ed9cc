"""Which sessions to process, with which settings, and which of them are already up to date.

A session's output goes to ``OUT/<name>/`` (a ``tensorpipe process`` output, plus ``evaluation/``
when evaluated) and its stamp to ``OUT/<name>.batch.json`` beside it. The stamp holds the
fingerprint of the run, a SHA-256 over the sizes and modification times of every file of the
session (and of a keypoint source outside it), the resolved settings of every stage that ran and
the software version, and the run's result row. A later ``batch`` with the same fingerprint and
a successful stamp skips the session and reuses the stored result; anything else runs it again.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

from handtraj.tensorpipe import __version__
from handtraj.tensorpipe.config import ConfigError, to_mapping
from handtraj.tensorpipe.evaluate.config import load_evaluate_config

#: suffix of the stamp file written beside each session's output folder
STAMP_SUFFIX = ".batch.json"
#: version of the stamp's layout; a change re-runs everything
STAMP_FORMAT = 1
#: folder of a session the detector writes into (left out of the fingerprint when batch detects)
KEYPOINT_FOLDER = "keypoints"


class PlanError(ValueError):
    """Settings that cannot be used for any session (bad config file, unknown preset)."""


@dataclass(frozen=True)
class Settings:
    """What every session of one ``batch`` run is processed with (the CLI's flags).

    Paths are absolute or relative to the working directory, except ``keypoints`` and ``truth``
    which are relative to each session folder (absolute paths are allowed too).
    """

    lifting: str = "itp"
    config: str | None = None
    preset: str | None = None
    device: str = "cpu"
    keypoints: str | None = None
    detect: str | None = None
    detect_config: str | None = None
    evaluate: bool = False
    truth: str = "ground_truth/vicon.csv"
    evaluate_config: str | None = None
    plots: bool = False
    threads: int = 1


@dataclass
class Job:
    """One session's work: everything a worker needs, picklable and JSON-able.

    Attributes:
        name: unique name of the session in this batch (its output folder's name).
        session: the session folder (absolute).
        out_dir: its output folder ``OUT/<name>`` (absolute).
        settings: the run's :class:`Settings` as a mapping.
        resolved: the resolved settings of every stage (part of the fingerprint).
        fingerprint: hex SHA-256 of inputs + resolved settings + software version.
        problem: why the session cannot even start (not a session folder, ...), else None.
    """

    name: str
    session: str
    out_dir: str
    settings: dict[str, Any]
    resolved: dict[str, Any] = field(default_factory=dict)
    fingerprint: str = ""
    problem: str | None = None

    @property
    def stamp_path(self) -> Path:
        return Path(self.out_dir).with_name(Path(self.out_dir).name + STAMP_SUFFIX)


# ---------------------------------------------------------------------------- finding sessions
def _is_session(path: Path) -> bool:
    return (path / "session.json").is_file()


def expand_sources(sources: Iterable[str | Path]) -> list[tuple[Path, str | None]]:
    """Session folders from command-line arguments: folders, list files and globs.

    A folder with ``session.json`` is a session. A file is a list: one path per line (relative to
    the list's folder), ``#`` comments and blank lines ignored. An argument with ``*``, ``?`` or
    ``[`` is a glob (for when the shell did not expand it), matched in sorted order.

    Returns:
        ``(path, problem)`` per session in the order given, duplicates removed; ``problem`` says
        why a path cannot be processed (missing, not a session), else None.
    """
    found: list[tuple[Path, str | None]] = []
    for source in sources:
        text = str(source)
        path = Path(text).expanduser()
        if any(ch in text for ch in "*?[") and not path.exists():
            matches = sorted(glob.glob(os.path.expanduser(text)))
            matches = [m for m in matches if _is_session(Path(m))]
            if not matches:
                found.append((path, f"the pattern {text} matches no session folder"))
            found.extend((Path(m), None) for m in matches)
        elif path.is_dir():
            if _is_session(path):
                found.append((path, None))
            else:
                inner = sorted(p for p in path.iterdir() if _is_session(p)) if os.access(path, os.R_OK) else []
                hint = f" (it holds {len(inner)} session(s): pass '{text}/*')" if inner else ""
                found.append((path, f"{text} is not a session folder (no session.json){hint}"))
        elif path.is_file():
            found.extend(_read_list(path))
        else:
            found.append((path, f"{text} does not exist"))
    unique: dict[str, tuple[Path, str | None]] = {}
    for path, problem in found:
        unique.setdefault(str(path.resolve()), (path, problem))
    return list(unique.values())


def _read_list(list_file: Path) -> list[tuple[Path, str | None]]:
    out: list[tuple[Path, str | None]] = []
    try:
        lines = list_file.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        return [(list_file, f"cannot read the session list {list_file}: {exc}")]
    for number, line in enumerate(lines, 1):
        entry = line.split("#", 1)[0].strip()
        if not entry:
            continue
        path = Path(entry).expanduser()
        if not path.is_absolute():
            path = list_file.parent / path
        if _is_session(path):
            out.append((path, None))
        else:
            reason = "does not exist" if not path.exists() else "is not a session folder (no session.json)"
            out.append((path, f"{list_file} line {number}: {entry} {reason}"))
    return out


def unique_names(paths: list[Path]) -> list[str]:
    """Output folder names: the session folder's name, with a short hash of its path where two collide."""
    names = [p.name or "session" for p in paths]
    counts: dict[str, int] = {}
    for name in names:
        counts[name] = counts.get(name, 0) + 1
    return [name if counts[name] == 1 else f"{name}-{hashlib.sha1(str(p.resolve()).encode()).hexdigest()[:8]}"
            for name, p in zip(names, paths)]


# ---------------------------------------------------------------------------- settings and fingerprint
def resolve_settings(settings: Settings) -> dict[str, Any]:
    """The settings every stage will really use, as plain data (config files read and validated).

    Raises:
        PlanError: a config file, preset or lifting name that the stage refuses.
    """
    # torch-heavy stages imported here, not at the top: `batch --help` imports this module
    from handtraj.tensorpipe.process.pipeline import resolve_config

    resolved: dict[str, Any] = {"software_version": __version__, "stamp_format": STAMP_FORMAT}
    try:
        resolved["process"] = to_mapping(resolve_config(settings.config, settings.lifting, settings.preset))
        if settings.detect:
            from handtraj.tensorpipe.keypoints.detect import load_detect_config

            resolved["detect"] = to_mapping(load_detect_config(settings.detect_config, {"backend": settings.detect}))
        if settings.evaluate:
            resolved["evaluate"] = to_mapping(load_evaluate_config(settings.evaluate_config))
    except (ConfigError, OSError) as exc:
        raise PlanError(str(exc)) from None
    resolved["run"] = {"lifting": settings.lifting, "device": settings.device, "keypoints": settings.keypoints,
                       "detect": settings.detect, "evaluate": settings.evaluate,
                       "truth": settings.truth if settings.evaluate else None, "plots": settings.plots}
    return resolved


def _tree_entries(root: Path, skip: set[str]) -> list[list[Any]]:
    """``[relative path, size, mtime_ns]`` of every file under ``root``, sorted; top-level names in ``skip`` left out."""
    entries: list[list[Any]] = []
    stack = [(root, "")]
    while stack:
        folder, prefix = stack.pop()
        try:
            with os.scandir(folder) as it:
                for entry in it:
                    rel = f"{prefix}{entry.name}"
                    if not prefix and entry.name in skip:
                        continue
                    if entry.is_dir(follow_symlinks=True):
                        stack.append((Path(entry.path), rel + "/"))
                    else:
                        st = entry.stat(follow_symlinks=True)
                        entries.append([rel, st.st_size, st.st_mtime_ns])
        except OSError as exc:
            entries.append([prefix or ".", "unreadable", str(exc)])
    entries.sort(key=lambda e: e[0])
    return entries


def input_entries(session: Path, settings: Settings) -> dict[str, Any]:
    """Sizes and modification times of everything a session's run reads.

    The whole session folder (recording, keypoint stores, OpenPose files, ground truth), except
    its ``keypoints/`` folder when batch runs the detector (that is the detector's output), plus a
    keypoint source or truth file given outside the session.
    """
    skip = {KEYPOINT_FOLDER} if settings.detect else set()
    inputs: dict[str, Any] = {"session": _tree_entries(session, skip)}
    for key in ("keypoints", "truth"):
        value = getattr(settings, key)
        if value is None or (key == "truth" and not settings.evaluate):
            continue
        path = Path(value).expanduser()
        path = path if path.is_absolute() else session / path
        try:
            inside = path.resolve().is_relative_to(session.resolve())
        except OSError:
            inside = False
        if not inside:
            inputs[key] = _tree_entries(path, set()) if path.is_dir() else (
                [[path.name, path.stat().st_size, path.stat().st_mtime_ns]] if path.is_file() else [[str(path), "missing"]])
    return inputs


def fingerprint(inputs: dict[str, Any], resolved: dict[str, Any]) -> str:
    """Hex SHA-256 of the inputs' listing and the resolved settings (canonical JSON)."""
    blob = json.dumps({"inputs": inputs, "settings": resolved}, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def plan_jobs(sources: Iterable[str | Path], out: str | Path, settings: Settings) -> list[Job]:
    """One :class:`Job` per session found in ``sources`` (see :func:`expand_sources`), fingerprinted.

    Raises:
        PlanError: settings no session could run with.
    """
    resolved = resolve_settings(settings)
    found = expand_sources(sources)
    out_root = Path(out).expanduser().resolve()
    names = unique_names([p for p, _ in found])
    jobs = []
    for (path, problem), name in zip(found, names):
        job = Job(name=name, session=str(path.resolve()), out_dir=str(out_root / name), settings=asdict(settings),
                  resolved=resolved, problem=problem)
        if problem is None:
            if out_root == path.resolve() or out_root.is_relative_to(path.resolve()):
                job.problem = f"--out {out} lies inside the session {path}; choose a folder outside every session"
            else:
                job.fingerprint = fingerprint(input_entries(path, settings), resolved)
        jobs.append(job)
    return jobs


# ---------------------------------------------------------------------------- stamps
def read_stamp(job: Job) -> dict[str, Any] | None:
    """The stamp of a previous run of this job's session, or None (absent or unreadable)."""
    try:
        stamp = json.loads(job.stamp_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return stamp if isinstance(stamp, dict) else None


def is_up_to_date(job: Job) -> dict[str, Any] | None:
    """The stored result when the session was processed successfully with the same fingerprint, else None."""
    stamp = read_stamp(job)
    if (stamp and stamp.get("status") == "ok" and stamp.get("fingerprint") == job.fingerprint
            and (Path(job.out_dir) / "metadata.json").is_file() and isinstance(stamp.get("result"), dict)):
        return stamp["result"]
    return None


def write_stamp(job: Job, status: str, result: dict[str, Any] | None = None) -> None:
    """Write ``OUT/<name>.batch.json`` atomically (a killed run never leaves half a stamp)."""
    stamp = {"format": STAMP_FORMAT, "status": status, "session": job.session, "fingerprint": job.fingerprint,
             "settings": job.resolved, "result": result}
    path = job.stamp_path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(stamp, indent=2, sort_keys=True, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)
