"""``tensorpipe check``: validate a session folder and say what is missing or damaged.

Checks: the manifest is readable; every frame's files lie inside the session, are regular files
and decode (JPG through OpenCV, then strictly through libjpeg-turbo via simplejpeg, which turns the
corrupt-data warnings OpenCV only prints into errors; ``.npy`` through numpy, with the camera's size and the
manifest's depth unit); a depth frame has at least one valid pixel (all zero or all NaN is
flagged); timestamps strictly increase; gaps (intervals above ``gap_factor`` median intervals) and
the effective rate (frames - 1 over the duration: the mean rate, the same number the report shows);
the fraction of invalid depth pixels; the recorder's counters; whether the recording ended
cleanly (a partial last row, leftover temporary files, a stale manifest).

Exit status: 0 intact, 1 damaged (bad frames, unreadable manifest/index, timestamps not
increasing), 2 incomplete but every listed frame good (cut off mid-recording).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from handtraj.tensorpipe.session import FrameError, Session, SessionError, read_regular_file

OK, DAMAGED, INCOMPLETE = 0, 1, 2


@dataclass
class BadFrame:
    position: int
    index: int
    file: str
    why: str


@dataclass
class CheckReport:
    session: str
    status: int = OK
    error: str | None = None  #: the session could not be opened at all
    frames: int = 0
    manifest_frame_count: int | None = None
    ended_cleanly: bool | None = None
    stop_reason: str | None = None
    counters: dict = field(default_factory=dict)
    nominal_rate_hz: float | None = None
    duration_s: float = 0.0
    effective_rate_hz: float | None = None
    median_interval_s: float | None = None
    max_interval_s: float | None = None
    gaps: list[dict] = field(default_factory=list)  #: {position, index, interval_s, missing_frames}
    index_gaps: int = 0  #: frame indices missing between the first and last
    non_increasing: list[int] = field(default_factory=list)  #: positions whose timestamp <= the one before
    invalid_depth_fraction: dict = field(default_factory=dict)  #: mean, min, max over good frames
    bad_frames: list[BadFrame] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  #: damage or incompleteness, in words
    notes: list[str] = field(default_factory=list)
    parts: int = 1

    def to_dict(self) -> dict:
        return asdict(self)


def jpeg_damage(data: bytes) -> str | None:
    """What libjpeg reports about a JPG that OpenCV decoded anyway, or None when it is intact.

    OpenCV decodes a JPG with corrupt entropy-coded data and only prints libjpeg's "Corrupt JPEG
    data" warning to stderr, returning an image with grey or smeared blocks. simplejpeg decodes
    with libjpeg-turbo's stop-on-warning flag (``strict=True``), so every such warning is an
    error here. The end-of-image marker is checked first (a cut-off file).
    """
    import simplejpeg

    if not data.startswith(b"\xff\xd8"):
        return "not a JPG (no start-of-image marker)"
    if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        return "JPG truncated (no end-of-image marker)"
    try:
        simplejpeg.decode_jpeg(data, colorspace="BGR", strict=True)
    except (ValueError, RuntimeError) as exc:
        return f"libjpeg reports corrupt JPG data: {str(exc)[:200]}"
    return None


def check_session(path: str | Path, gap_factor: float = 1.5, max_listed_gaps: int = 50) -> CheckReport:
    import cv2

    path = Path(path)
    report = CheckReport(session=str(path))
    try:
        session = Session.open(path)
    except SessionError as exc:
        report.status, report.error = DAMAGED, str(exc)
        return report
    manifest = session.manifest
    report.frames = len(session)
    report.parts = len(session.parts)
    report.manifest_frame_count = manifest.get("frame_count")
    report.ended_cleanly = bool(manifest.get("ended_cleanly"))
    report.stop_reason = manifest.get("stop_reason")
    report.counters = dict(manifest.get("counters") or {})
    report.nominal_rate_hz = session.nominal_rate_hz
    incomplete: list[str] = []
    damaged: list[str] = []
    for message in session.problems:
        (incomplete if "incomplete" in message or "frame_count" in message else damaged).append(message)
    if not report.ended_cleanly:
        incomplete.append(f"{path / 'session.json'}: ended_cleanly is false (recording cut off or stopped by an error"
                          + (f": {report.stop_reason}" if report.stop_reason else "") + ")")
    if report.manifest_frame_count is not None and report.manifest_frame_count != report.frames and not report.ended_cleanly:
        report.notes.append(f"manifest frame_count {report.manifest_frame_count} is stale; frames.csv lists {report.frames}")
    leftovers = sorted(str(p.relative_to(path)) for p in path.rglob(".*.tmp"))
    if leftovers:
        incomplete.append(f"{len(leftovers)} unfinished temporary file(s) (writes cut off): {leftovers[:5]}")

    # ---------------------------------------------------------------- frames
    invalid = []
    for position in range(len(session)):
        index = int(session.frame_indices[position])
        for stream in session.streams:
            file = "?"
            try:
                file = session.file(position, stream)
                if stream in ("rgb", "color"):
                    session.rgb(position) if stream == "rgb" else session.color(position)
                    damage = jpeg_damage(read_regular_file(file))
                    if damage:
                        raise FrameError(index, file, damage)
                elif stream == "depth":
                    depth = session.depth(position)
                    invalid.append(float(np.mean(depth == 0)))
                    if invalid[-1] == 1.0:
                        raise FrameError(index, file, "depth has no valid pixel (all zero, NaN or negative)")
                else:
                    bigdepth = session.bigdepth(position)
                    if not np.any(bigdepth > 0):
                        raise FrameError(index, file, "bigdepth has no valid pixel (all zero, NaN or negative)")
            except FrameError as exc:
                report.bad_frames.append(BadFrame(position, index, str(exc.file), exc.why))
            except OSError as exc:
                report.bad_frames.append(BadFrame(position, index, str(file), f"unreadable: {exc.strerror or exc}"))
            except cv2.error as exc:  # OpenCV's own failures on damaged data
                report.bad_frames.append(BadFrame(position, index, str(file), f"OpenCV: {exc}"))
    if report.bad_frames:
        damaged.append(f"{len({b.position for b in report.bad_frames})} damaged frame(s)")
    if invalid:
        arr = np.asarray(invalid)
        report.invalid_depth_fraction = {"mean": float(arr.mean()), "min": float(arr.min()), "max": float(arr.max())}

    # ---------------------------------------------------------------- timing
    t = session.timestamps
    if len(t) >= 2:
        dt = np.diff(t)
        report.duration_s = float(t[-1] - t[0])
        report.effective_rate_hz = float((len(t) - 1) / report.duration_s) if report.duration_s > 0 else None
        report.median_interval_s = float(np.median(dt))
        report.max_interval_s = float(dt.max())
        report.non_increasing = [int(p) + 1 for p in np.flatnonzero(dt <= 0)]
        if report.non_increasing:
            damaged.append(f"timestamps not increasing at {len(report.non_increasing)} position(s): {report.non_increasing[:10]}")
        # A gap is measured against the recording's own typical interval (the median), not the
        # nominal rate: a Kinect offers 30 fps but a session stores what the writer keeps up with
        # (the thesis stored ~15 fps), and every interval of such a session is not a gap.
        period = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 1.0 / session.nominal_rate_hz
        long = np.flatnonzero(dt > gap_factor * period)
        for p in long[:max_listed_gaps]:
            report.gaps.append({"position": int(p) + 1, "index": int(session.frame_indices[p + 1]),
                                "interval_s": float(dt[p]), "missing_frames": int(round(dt[p] / period)) - 1})
        if len(long):
            report.notes.append(f"{len(long)} gap(s) longer than {gap_factor:g} median intervals "
                                f"({gap_factor * period * 1e3:.0f} ms)")
    if len(session):
        idx = session.frame_indices
        report.index_gaps = int(idx[-1] - idx[0] + 1 - len(idx))
        if report.index_gaps:
            report.notes.append(f"{report.index_gaps} frame index(es) missing between the first and the last "
                                "(frames lost while writing or to a crash)")
    counters = report.counters
    if counters.get("dropped"):
        report.notes.append(f"the recorder dropped {counters['dropped']} of {counters.get('offered', '?')} frames")

    report.problems = damaged + incomplete
    report.status = DAMAGED if damaged else INCOMPLETE if incomplete else OK
    return report


def format_report(report: CheckReport, max_bad: int = 50) -> str:
    lines = [f"session {report.session}"]
    if report.error:
        lines.append(f"  DAMAGED: {report.error}")
        return "\n".join(lines)
    status = {OK: "OK", DAMAGED: "DAMAGED", INCOMPLETE: "INCOMPLETE"}[report.status]
    lines.append(f"  status: {status}")
    lines.append(f"  frames: {report.frames} (manifest says {report.manifest_frame_count}), parts: {report.parts}")
    lines.append(f"  ended cleanly: {report.ended_cleanly}" + (f" ({report.stop_reason})" if report.stop_reason else ""))
    if report.counters:
        lines.append("  counters: " + ", ".join(f"{k} {v}" for k, v in report.counters.items()))
    if report.effective_rate_hz is not None:
        lines.append(f"  duration {report.duration_s:.3f} s, effective rate {report.effective_rate_hz:.2f} Hz "
                     f"(nominal {report.nominal_rate_hz:g} Hz), median interval {report.median_interval_s * 1e3:.1f} ms, "
                     f"longest {report.max_interval_s * 1e3:.1f} ms")
    if report.gaps:
        shown = ", ".join(f"before position {g['position']} ({g['interval_s'] * 1e3:.0f} ms)" for g in report.gaps[:10])
        lines.append(f"  gaps: {shown}" + (" ..." if len(report.gaps) > 10 else ""))
    if report.invalid_depth_fraction:
        f = report.invalid_depth_fraction
        lines.append(f"  invalid depth pixels: mean {f['mean']:.1%}, min {f['min']:.1%}, max {f['max']:.1%}")
    for note in report.notes:
        lines.append(f"  note: {note}")
    for problem in report.problems:
        lines.append(f"  problem: {problem}")
    if report.bad_frames:
        lines.append("  bad frames:")
        for bad in report.bad_frames[:max_bad]:
            lines.append(f"    frame {bad.index} (position {bad.position}): {bad.file}: {bad.why}")
        if len(report.bad_frames) > max_bad:
            lines.append(f"    ... and {len(report.bad_frames) - max_bad} more (see --json)")
    return "\n".join(lines)
