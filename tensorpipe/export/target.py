"""Where an export goes: never over data it did not write, replaced only whole and only with ``force``.

An export is built under a temporary name beside the target and renamed into place when complete,
so a failed export leaves the previous one (or nothing) behind, never a half-written dataset.
"""

from __future__ import annotations

import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable, Iterator

#: ``tool`` field of every export's own record (LeRobot: meta/handtraj.json; HDF5: a root attribute)
EXPORT_TOOL = "tensorpipe export"
EXPORT_VERSION = 1


class ExportError(ValueError):
    """An export that cannot be written; the message says why and what to do."""


def export_record(**fields) -> dict:
    return {"tool": EXPORT_TOOL, "export_version": EXPORT_VERSION, **fields}


def is_export_record(text: str | bytes | None) -> bool:
    try:
        return json.loads(text).get("tool") == EXPORT_TOOL if text else False
    except (ValueError, AttributeError):
        return False


def check_target(target: Path, force: bool, written_by_us: Callable[[Path], bool], inputs: Iterable[Path]) -> None:
    """Refuse a target that exists (without ``force``), that an export did not write, or that holds an input."""
    target = target.expanduser().resolve()
    for source in inputs:
        source = Path(source).expanduser().resolve()
        if source == target or source.is_relative_to(target):
            raise ExportError(f"--out {target} would replace the input {source}; choose another path")
    if not target.exists() and not target.is_symlink():
        return
    if not force:
        raise ExportError(f"--out {target} exists; pass --force to replace an earlier export there")
    if not written_by_us(target):
        raise ExportError(f"--out {target} exists and was not written by `{EXPORT_TOOL}`; refusing to replace it "
                          "even with --force (move it away or choose another path)")


@contextmanager
def staged(target: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success swap it into place (replacing the old export)."""
    target = target.expanduser().resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    _remove(temporary)
    try:
        yield temporary
    except BaseException:
        _remove(temporary)
        raise
    old = target.with_name(f".{target.name}.old-{os.getpid()}")
    if target.exists():
        os.replace(target, old)
    os.replace(temporary, target)
    _remove(old)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
