"""Output folders that no command writes over by accident, written as a whole.

Every command that writes results (``process``, ``evaluate``, ``robot``, ``report``, ``render``,
``demo``) goes through :class:`OutputFolder`:

- **Ownership.** The folder keeps a manifest, :data:`MANIFEST_NAME`, of the files tensorpipe
  commands wrote into it (path, command, the source it was computed from, size, SHA-256). A file
  that exists and is not in the manifest is the user's and is never replaced, not even with
  ``--force``; a file in the manifest is replaced only with ``--force``. Either refusal is one line
  naming the file. A folder that is a recorded session is never written into.
- **Whole runs.** The command writes its files into a staging folder inside the output folder
  (same file system, so the final moves are renames). When the command fails (disk full, a
  crash, an exception), the staging folder is removed and nothing in the folder changed. When it
  succeeds, the manifest is marked *replacing*, the files are renamed into place, the previous
  run's files that the new run did not write are removed, and the manifest is marked *complete*.
- **Readers.** :func:`verify_outputs` accepts a folder only when the writing command's run is
  complete and every file it reads still has the size and hash the manifest recorded, so a reader
  sees one run or refuses: never new trajectories beside an old ``metadata.json``. A folder
  without a manifest (written by hand, or by an older version) is read as it is.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
import weakref
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator

MANIFEST_NAME = ".tensorpipe-outputs.json"
MANIFEST_VERSION = 1
STAGING_PREFIX = ".tensorpipe-staging-"


class OutputGuardError(ValueError):
    """An output folder or file that must not be written, or a half-written one; names the file."""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _is_session(folder: Path) -> bool:
    return (folder / "session.json").exists() or (folder / "frames.csv").exists()


def read_manifest(folder: str | Path) -> dict[str, Any] | None:
    """The folder's manifest, or None when it has none.

    Raises:
        OutputGuardError: the manifest exists but is not one (the message names it).
    """
    path = Path(folder) / MANIFEST_NAME
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise OutputGuardError(f"{path}: unreadable ({exc})") from None
    try:
        manifest = json.loads(text)
    except (ValueError, RecursionError):
        manifest = None
    if (not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict)
            or not isinstance(manifest.get("runs"), dict)
            or not all(isinstance(v, dict) for v in list(manifest["files"].values()) + list(manifest["runs"].values()))):
        raise OutputGuardError(f"{path}: not a tensorpipe output manifest; move it away to write here")
    return manifest


def _write_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    path = folder / MANIFEST_NAME
    tmp = folder / f".{MANIFEST_NAME}.tmp"
    try:
        tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _relative_files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() or p.is_symlink())


class OutputFolder:
    """One command's output folder.

    Args:
        folder: where the files go (created on :meth:`staged`'s success at the latest).
        command: the command's name (``process``, ``evaluate``, ...), recorded per file.
        force: replace files that tensorpipe wrote here before; never the user's files.
        source: what the outputs are computed from (a session, a process output), for messages.

    Raises:
        OutputGuardError: the folder is a recorded session, is not a folder, or has a broken manifest.
    """

    def __init__(self, folder: str | Path, command: str, *, force: bool = False, source: str | Path | None = None):
        self.folder = Path(folder)
        self.command = command
        self.force = force
        self.source = None if source is None else str(source)
        if self.folder.exists() and not self.folder.is_dir():
            raise OutputGuardError(f"{self.folder} exists and is not a folder; refusing to write over it")
        if _is_session(self.folder):
            raise OutputGuardError(f"{self.folder} is a recorded session; refusing to write `{command}` results into it")
        self.manifest = read_manifest(self.folder) or {"format_version": MANIFEST_VERSION, "files": {}, "runs": {}}

    # ------------------------------------------------------------------ checks
    def check(self, names: Iterable[str]) -> None:
        """Refuse, naming the first file, when writing ``names`` (relative paths) would replace
        a user's file, or a tensorpipe file without ``force``."""
        for name in names:
            target = self.folder / name
            if not (target.exists() or target.is_symlink()):
                continue
            entry = self.manifest["files"].get(name)
            if entry is None or target.is_dir():
                raise OutputGuardError(f"{target} exists and was not written by tensorpipe; refusing to replace it "
                                       "(move it away or choose another folder)")
            if not self.force:
                written_by = f"`{entry.get('command', '?')}`" + (f" from {entry['source']}" if entry.get("source") else "")
                raise OutputGuardError(f"{target} exists (written by {written_by}); pass --force to replace it")

    # ------------------------------------------------------------------ writing
    @contextlib.contextmanager
    def staged(self, expected: Iterable[str] = ()) -> Iterator[Path]:
        """A staging folder to write the outputs into; committed as a whole when the block ends.

        Args:
            expected: names the command will write, checked before anything is computed or
                written (the final set is checked again at commit).

        Yields:
            The staging folder; write every output file under it with the relative path it will have.

        Raises:
            OutputGuardError: a file must not be replaced, or the disk is full (naming the file
                being written); the output folder is then unchanged.
        """
        self.check(expected)
        staging = self._new_staging()
        try:
            yield staging
            self._move_in(staging)
        except OSError as exc:  # the caller's writes hit a full disk: one line naming the file
            raise OutputGuardError(self._describe(exc, staging)) from None
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def begin(self, expected: Iterable[str] = ()) -> Path:
        """:meth:`staged` for code that cannot wrap its writes in a ``with`` block: returns the
        staging folder; :meth:`commit` moves it in. A staging folder never committed is removed
        when this object is collected (or at exit), so a failed run leaves nothing behind."""
        self.check(expected)
        self._staging = self._new_staging()
        self._cleanup = weakref.finalize(self, shutil.rmtree, self._staging, True)
        return self._staging

    def commit(self) -> None:
        """Move what :meth:`begin`'s staging folder holds into the output folder, as a whole."""
        try:
            self._move_in(self._staging)
        finally:
            self._cleanup()

    def _new_staging(self) -> Path:
        """A fresh staging folder inside the output folder (created if need be)."""
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            return Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=self.folder))
        except OSError as exc:
            raise OutputGuardError(f"cannot create the output folder {self.folder}: {exc.strerror or exc}") from None

    def _move_in(self, staging: Path) -> None:
        """Check and rename a staging folder's files into the output folder, as a whole."""
        try:
            names = _relative_files(staging)
            self.check(names)
            self._commit(staging, names)
        except OSError as exc:
            raise OutputGuardError(self._describe(exc, staging)) from None

    def final(self, path: str | Path) -> Path:
        """Where a file under :meth:`begin`'s staging folder ends up."""
        return self.folder / Path(path).relative_to(self._staging)

    def _describe(self, exc: OSError, staging: Path) -> str:
        name = exc.filename
        if name is None:
            # write()/close() errors carry no file name: the newest file staged is the one being written.
            staged = [p for p in staging.rglob("*") if p.is_file()]
            name = max(staged, key=lambda p: p.stat().st_mtime_ns, default=None)
        if name is not None:
            with contextlib.suppress(ValueError):
                name = self.folder / Path(name).relative_to(staging)
        reason = "No space left on device" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
        return (f"{name or self.folder}: {reason}; `{self.command}` wrote nothing into {self.folder} "
                "(its previous files are unchanged)")

    def _commit(self, staging: Path, names: list[str]) -> None:
        files = self.manifest["files"]
        previous = [name for name, entry in files.items() if entry.get("command") == self.command and name not in names]
        new_entries = {}
        for name in names:
            path = staging / name
            new_entries[name] = {"command": self.command, "source": self.source, "size": path.stat().st_size,
                                 "sha256": _sha256(path)}
        run = {"state": "replacing", "source": self.source,
               "time": datetime.now(timezone.utc).isoformat(timespec="seconds"), "files": names}
        # First say a replacement is under way (with both runs' files owned), then move, then finish.
        self.manifest["runs"][self.command] = run
        files.update(new_entries)
        _write_manifest(self.folder, self.manifest)
        for name in names:
            target = self.folder / name
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(staging / name, target)
        if self.force:
            for name in previous:  # the previous run's files this run did not write again
                with contextlib.suppress(FileNotFoundError):
                    (self.folder / name).unlink()
                del files[name]
        run["state"] = "complete"
        _write_manifest(self.folder, self.manifest)


def verify_outputs(folder: str | Path, command: str, names: Iterable[str]) -> None:
    """Refuse a folder whose ``command`` run is not complete or whose ``names`` changed since.

    A folder without a manifest, or whose manifest has no run of ``command``, is accepted as it is.

    Raises:
        OutputGuardError: naming the folder or the first file that does not match.
    """
    folder = Path(folder)
    manifest = read_manifest(folder)
    if manifest is None or command not in manifest["runs"]:
        return
    run = manifest["runs"][command]
    if run.get("state") != "complete":
        raise OutputGuardError(f"{folder}: a `{command}` run was cut off while replacing its files; the folder may "
                               f"hold a mix of two runs. Run `{command}` again with --force")
    for name in names:
        entry = manifest["files"].get(name)
        path = folder / name
        if entry is None or entry.get("command") != command:
            continue
        try:
            same = path.stat().st_size == entry.get("size") and _sha256(path) == entry.get("sha256")
        except OSError:
            same = False
        if not same:
            raise OutputGuardError(f"{path} is not the file `{command}` wrote with the rest of {folder} (changed or "
                                   f"missing since); run `{command}` again with --force")


def write_owned_file(path: str | Path, data: bytes, command: str, *, force: bool = False,
                     source: str | Path | None = None) -> Path:
    """Write one file through an :class:`OutputFolder` of its parent (ownership, whole or nothing).

    Raises:
        OutputGuardError: a file the command must not replace, a session folder, a full disk.
    """
    path = Path(path)
    with OutputFolder(path.parent, command, force=force, source=source).staged([path.name]) as staging:
        (staging / path.name).write_bytes(data)
    return path
