"""``tensorpipe report OUT``: one self-contained HTML page a person reads.

Sections: session summary, validity per hand over time, trajectories and orientation plots,
overlay stills, the evaluation table (``OUT/evaluation/metrics.json``), robot feasibility
(``OUT/robot/feasibility.json``) and the exact command and settings from ``OUT/metadata.json``.
Plots are matplotlib Agg PNGs and stills OpenCV PNGs, embedded as base64: the page needs no other
file and no network. JSON results are shown as they are (keys it does not know included), so the
report follows the evaluation and robot stages without code changes.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import shlex
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.tensorpipe import __version__
from handtraj.tensorpipe.viz import plots
from handtraj.tensorpipe.viz.config import VizConfig, load_viz_config
from handtraj.tensorpipe.process.outputs import OutputError
from handtraj.tensorpipe.viz.inputs import GroundTruth, ProcessedRun, load_run
from handtraj.tensorpipe.output_guard import write_owned_file
from handtraj.tensorpipe.viz.overlay_video import OverlayRenderer, default_still_positions

log = logging.getLogger(__name__)

CSS = """
body { font-family: -apple-system, 'Segoe UI', 'DejaVu Sans', Arial, sans-serif; margin: 0; background: #f4f5f7; color: #1d2330; }
main { max-width: 1180px; margin: 0 auto; padding: 20px 28px 60px; }
h1 { font-size: 26px; margin: 10px 0 4px; } h2 { font-size: 19px; margin: 34px 0 10px; border-bottom: 2px solid #d6dae2; padding-bottom: 4px; }
h3 { font-size: 15px; margin: 18px 0 6px; }
.sub { color: #5b6475; font-size: 13px; margin-bottom: 14px; }
table { border-collapse: collapse; background: white; font-size: 13px; margin: 6px 0 12px; }
th, td { border: 1px solid #d6dae2; padding: 4px 9px; text-align: left; vertical-align: top; }
th { background: #e9ecf2; font-weight: 600; } td.num { text-align: right; font-variant-numeric: tabular-nums; font-family: 'DejaVu Sans Mono', monospace; }
img.plot { display: block; max-width: 100%; height: auto; background: white; border: 1px solid #d6dae2; margin: 6px 0; }
.stills { display: grid; grid-template-columns: repeat(auto-fill, minmax(520px, 1fr)); gap: 10px; }
.stills figure { margin: 0; background: white; border: 1px solid #d6dae2; padding: 6px; }
.stills img { width: 100%; } figcaption { font-size: 12px; color: #5b6475; }
pre { background: #1d2330; color: #e6e9ef; padding: 12px 14px; border-radius: 4px; overflow-x: auto; font-size: 12px; white-space: pre-wrap; word-break: break-word; }
.badge { display: inline-block; padding: 3px 10px; border-radius: 12px; font-weight: 600; font-size: 13px; }
.ok { background: #d5f2dc; color: #14532d; } .bad { background: #fbd9d9; color: #7f1d1d; } .none { background: #e9ecf2; color: #394150; }
.note { color: #5b6475; font-size: 13px; } ul.warn li { color: #8a4b08; font-size: 13px; }
nav.toc { background: white; border: 1px solid #d6dae2; padding: 8px 14px; margin: 0 0 16px; font-size: 14px; }
nav.toc ol { margin: 4px 0; padding-left: 20px; } video.overlay { max-width: 100%; background: black; }
table.matrix { margin: 0; font-size: 12px; } table.matrix td { border-color: #eceff4; padding: 1px 5px; }
td.unit { color: #5b6475; font-size: 12px; }
details { margin: 8px 0; } summary { cursor: pointer; font-size: 14px; margin: 4px 0; }
"""


# ---------------------------------------------------------------------------- small HTML helpers
def _e(value: Any) -> str:
    return html.escape(str(value))


#: lists longer than this are summarised in a cell (robot per-sample arrays hold thousands of values)
LONG_LIST = 12


def _format(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower() if value is not None else "—"
    if isinstance(value, float):
        if not np.isfinite(value):
            return "NaN" if np.isnan(value) else str(value)
        return f"{value:.4g}"
    if isinstance(value, list) and not value:
        return "none"
    if isinstance(value, list) and all(not isinstance(v, (dict, list)) for v in value):
        if len(value) > LONG_LIST:
            numbers = [v for v in value if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)]
            if len(numbers) == len([v for v in value if v is not None]) and numbers:
                return f"{len(value)} values, {_format(float(min(numbers)))} .. {_format(float(max(numbers)))}"
            return ", ".join(_format(v) for v in value[:LONG_LIST]) + f", … ({len(value) - LONG_LIST} more)"
        return ", ".join(_format(v) for v in value)
    if isinstance(value, dict):  # readable "key value; ..." rather than JSON
        text = "; ".join(f"{k} {_format(v)}" for k, v in value.items())
        return text if len(text) <= 300 else text[:300] + " …"
    if isinstance(value, list):  # a list of lists or mappings that is no small matrix
        return f"{len(value)} items (in the JSON file)"
    return str(value)


def _cell(value: Any) -> str:
    numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
    if _is_matrix(value):
        return f"<td>{_matrix(value)}</td>"
    return f'<td class="num">{_e(_format(value))}</td>' if numeric else f"<td>{_e(_format(value))}</td>"


def _is_matrix(value: Any) -> bool:
    """A short list of equally long lists of numbers (a pose, a 3-vector per hand, ...)."""
    return (isinstance(value, list) and 0 < len(value) <= 8 and all(isinstance(r, list) for r in value)
            and len({len(r) for r in value}) == 1 and 0 < len(value[0]) <= 8
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) or v is None for r in value for v in r))


def _matrix(value: list[list[Any]]) -> str:
    rows = "".join("<tr>" + "".join(f'<td class="num">{_e(_format(v))}</td>' for v in row) + "</tr>" for row in value)
    return f"<table class='matrix'><tbody>{rows}</tbody></table>"


#: unit of a metric from the end of its key (the stages name their numbers ``<what>_<unit>``)
UNIT_SUFFIXES = (
    ("_mm", "mm"), ("_m", "m"), ("_m_s", "m/s"), ("_s", "s"), ("_ms", "ms"), ("_deg", "deg"), ("_deg_s", "deg/s"),
    ("_rad", "rad"), ("_hz", "Hz"), ("_px", "px"), ("_fraction", "fraction 0..1"), ("_fractions", "fraction 0..1"),
    ("_ratio", "ratio"), ("_percent", "%"), ("_mb", "MB"), ("_bytes", "bytes"),
)
#: units of numbers whose key has no unit suffix
UNIT_NAMES = {
    "mse": "(m/δt)²", "mse_x": "(m/δt)²", "mse_y": "(m/δt)²", "mse_z": "(m/δt)²", "max_gradient": "m/δt",
    "normalised_mse": "1 (normalised)", "scale": "1 (ratio)", "coverage": "fraction 0..1",
    "coverage_within_our_span": "fraction 0..1", "margin": "fraction 0..1", "inlier_fraction": "fraction 0..1",
    "correlation": "1 (correlation)", "min_manipulability": "1 (Yoshikawa)", "manipulability": "1 (Yoshikawa)",
    "worst": "see reason", "peaks_s": "s", "offset_interval_s": "s", "peak_unexplained_fractions": "fraction 0..1",
    "format_version": "version", "software_version": "version", "base_in_frame": "4x4, m", "flange_to_tcp": "4x4, m",
    "rotation": "3x3", "translation": "m", "offset_m": "m",
}


def unit_of(key: str, value: Any) -> str:
    """The unit of the number(s) at dotted ``key`` ("count" for integers with no unit named, "" for
    text and flags)."""
    leaf = key.split(".")[-1].split("]")[-1].lower()
    if leaf in UNIT_NAMES:
        return UNIT_NAMES[leaf]
    for suffix, unit in sorted(UNIT_SUFFIXES, key=lambda su: -len(su[0])):
        if leaf.endswith(suffix):
            return unit
    numbers = value if isinstance(value, list) else [value]
    flat = [v for v in numbers if not isinstance(v, list)] + [x for v in numbers if isinstance(v, list) for x in v]
    if flat and all(isinstance(v, int) and not isinstance(v, bool) for v in flat):
        return "count"
    if flat and all(isinstance(v, (int, float)) and not isinstance(v, bool) or v is None for v in flat) and any(v is not None for v in flat):
        return "1"
    return ""


def _table(header: Iterable[str] | None, rows: Iterable[Iterable[Any]]) -> str:
    head = "" if header is None else "<thead><tr>" + "".join(f"<th>{_e(h)}</th>" for h in header) + "</tr></thead>"
    body = "".join("<tr>" + "".join(_cell(v) for v in row) + "</tr>" for row in rows)
    return f"<table>{head}<tbody>{body}</tbody></table>"


def _key_value_table(rows: Iterable[tuple[str, Any]]) -> str:
    body = "".join(f"<tr><th>{_e(key)}</th>{_cell(value)}<td class='unit'>{_e(unit_of(key, value))}</td></tr>"
                   for key, value in rows)
    return f"<table><thead><tr><th>item</th><th>value</th><th>unit</th></tr></thead><tbody>{body}</tbody></table>"


def _image(png: bytes, alt: str, css_class: str = "plot") -> str:
    return f'<img class="{css_class}" alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'


def _flatten(value: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """Nested mappings as ``(dotted.key, leaf)`` rows; lists of scalars stay one leaf."""
    if isinstance(value, dict):
        rows = []
        for key, item in value.items():
            rows.extend(_flatten(item, f"{prefix}.{key}" if prefix else str(key)))
        return rows or [(prefix, {})]
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        rows = []
        for index, item in enumerate(value):
            rows.extend(_flatten(item, f"{prefix}[{index}]"))
        return rows
    return [(prefix, value)]


def _per_hand(data: dict[str, Any]) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """Split off the part of a result keyed by hand (``hands: {left, right}`` or ``left``/``right`` at the top)."""
    if isinstance(data.get("hands"), dict) and set(data["hands"]) & set(HAND_NAMES):
        rest = {k: v for k, v in data.items() if k != "hands"}
        return data["hands"], rest
    hands = {k: v for k, v in data.items() if k in HAND_NAMES and isinstance(v, dict)}
    if hands:
        return hands, {k: v for k, v in data.items() if k not in hands}
    return None, data


def _is_records(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def _split_records(value: dict[str, Any], prefix: str = "") -> tuple[dict[str, Any], list[tuple[str, list]]]:
    """``value`` without its lists of records (at any depth), and those lists with their dotted paths."""
    kept: dict[str, Any] = {}
    records: list[tuple[str, list]] = []
    for key, item in value.items():
        path = f"{prefix}.{key}" if prefix else str(key)
        if _is_records(item):
            records.append((path, item))
        elif isinstance(item, dict):
            inner, found = _split_records(item, path)
            kept[key] = inner
            records.extend(found)
        else:
            kept[key] = item
    return kept, records


#: record tables longer than this are folded (robot segments can run to hundreds)
FOLD_RECORDS = 10


def _records_table(title: str, items: list[dict[str, Any]], max_rows: int) -> str:
    columns = list(dict.fromkeys(c for item in items for c in item))
    header = []
    for c in columns:
        unit = unit_of(c, next((item[c] for item in items if c in item), None))
        header.append(f"{c} ({unit})" if unit and unit not in ("count",) else c)
    table = _table(header, ([item.get(c, "") for c in columns] for item in items[:max_rows]))
    if len(items) > max_rows:
        table += f'<p class="note">{len(items) - max_rows} more not shown.</p>'
    if len(items) > FOLD_RECORDS:
        return f"<details><summary><b>{_e(title)}</b> ({len(items)})</summary>{table}</details>"
    return f"<h3>{_e(title)} ({len(items)})</h3>{table}"


#: keys shown folded away (long, for the curious): the stage's own settings
FOLDED_KEYS = ("settings",)
PER_SAMPLE_KEYS = ("per_sample",)


def json_section(data: dict[str, Any], max_rows: int) -> str:
    """A JSON result as tables: a metric x hand table for what is per hand, a key/value table for
    the rest, a table per list of records (problems, segments, ...), settings folded away."""
    parts = []
    data = dict(data)
    folded = {key: data.pop(key) for key in FOLDED_KEYS if key in data}
    hands, rest = _per_hand(data)
    records: list[tuple[str, list]] = []
    if hands:
        names = [h for h in HAND_NAMES if h in hands] + [h for h in hands if h not in HAND_NAMES]
        flat = {}
        for name in names:
            entry = hands[name] if isinstance(hands[name], dict) else {"value": hands[name]}
            # per-sample arrays belong in plots (and stay in the file), not in a table
            entry = {k: v for k, v in entry.items() if k not in PER_SAMPLE_KEYS}
            scalars, found = _split_records(entry)
            flat[name] = dict(_flatten(scalars))
            records.extend((f"{name}: {path}", items) for path, items in found)
        keys = list(dict.fromkeys(key for name in names for key in flat[name]))
        parts.append(_table(["metric", "unit"] + names,
                            ([key, unit_of(key, next((flat[n][key] for n in names if key in flat[n]), None))]
                             + [flat[name].get(key, "—") for name in names] for key in keys[:max_rows])))
        if len(keys) > max_rows:
            parts.append(f'<p class="note">{len(keys) - max_rows} more rows not shown.</p>')
    scalars, found = _split_records(rest)
    records = found + records
    if scalars:
        rows = _flatten(scalars)
        parts.append(_key_value_table(rows[:max_rows]))
        if len(rows) > max_rows:
            parts.append(f'<p class="note">{len(rows) - max_rows} more rows not shown.</p>')
    for title, items in records:
        parts.append(_records_table(title, items, max_rows))
    for key, value in folded.items():
        parts.append(f"<details><summary>{_e(key)}</summary><pre>{_e(_yaml(value))}</pre></details>")
    return "\n".join(parts)


NUMBER_CELL = '<td class="num">'


def markdown_table_html(text: str) -> str:
    """The Markdown that ``evaluate`` writes (``table.md``: headings, paragraphs, one pipe table) as HTML."""
    parts: list[str] = []
    table: list[list[str]] = []

    def inline(cell: str) -> str:
        escaped = _e(cell.strip())
        pieces = escaped.split("**")
        return "".join(f"<b>{p}</b>" if i % 2 else p for i, p in enumerate(pieces))

    def flush() -> None:
        if not table:
            return
        header, *body = table
        body = [row for row in body if not all(set(c.strip()) <= set("-: ") for c in row)]
        head = "".join(f"<th>{inline(c)}</th>" for c in header)
        rows = "".join("<tr>" + "".join((NUMBER_CELL if i else "<td>") + inline(c) + "</td>" for i, c in enumerate(row)) + "</tr>"
                       for row in body)
        parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        table.clear()

    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("|"):
            table.append(stripped.strip("|").split("|"))
            continue
        flush()
        if stripped.startswith("#"):
            parts.append(f"<h3>{inline(stripped.lstrip('#'))}</h3>")
        elif stripped:
            parts.append(f"<p class='note'>{inline(stripped)}</p>")
    flush()
    return "\n".join(parts)


def _verdict(data: dict[str, Any]) -> str:
    """Badges for the top-level yes/no results (``feasible``, ``feasible_after_time_scaling``, ``ok``...)."""
    badges = []
    for key, value in data.items():
        if isinstance(value, bool) and (key.startswith("feasible") or key in ("ok", "passed", "success")):
            label = key.replace("_", " ")
            badges.append(f'<span class="badge {"ok" if value else "bad"}">{_e(label)}: {"yes" if value else "no"}</span>')
    return f"<p>{' '.join(badges)}</p>" if badges else ""


# ---------------------------------------------------------------------------- sections
def _session_manifest(run: ProcessedRun) -> tuple[dict[str, Any] | None, Any]:
    """The session's manifest and the opened session (None where it cannot be opened)."""
    try:
        session = run.open_session()
    except OutputError as exc:
        run.warnings.append(str(exc))
        path = run.session_path()
        if path is not None and (path / "session.json").is_file():
            try:
                return json.loads((path / "session.json").read_text(encoding="utf-8")), None
            except (OSError, ValueError):
                pass
        return None, None
    return session.manifest, session


def summary_section(run: ProcessedRun, manifest: dict[str, Any] | None, session) -> str:
    rows: list[tuple[str, Any]] = [("processing output", str(run.out_dir.resolve())),
                                   ("session", str(run.session_path() or "not named in metadata.json"))]
    if manifest:
        device = manifest.get("device") or {}
        rows.append(("device", " ".join(str(device.get(k)) for k in ("model", "serial") if device.get(k)) or "unknown"))
        camera = manifest.get("camera") or {}
        if camera:
            rows.append(("camera (registered frame)", f"{camera.get('width')}x{camera.get('height')} px, fx {_format(camera.get('fx'))}, "
                                                      f"fy {_format(camera.get('fy'))}, cx {_format(camera.get('cx'))}, cy {_format(camera.get('cy'))}"))
        rows += [("depth unit", manifest.get("depth_unit")), ("nominal rate (Hz)", manifest.get("nominal_rate_hz")),
                 ("recording started", manifest.get("start_time")), ("ended cleanly", manifest.get("ended_cleanly"))]
        if manifest.get("counters"):
            rows.append(("recorder counters", manifest["counters"]))
    if session is not None and len(session):
        stamps = np.asarray(session.timestamps, np.float64)
        rows.append(("frames", len(session)))
        if len(stamps) > 1:
            gaps = np.diff(stamps)
            duration = float(stamps[-1] - stamps[0])
            # the mean rate, as `tensorpipe check` reports it; the median interval beside it
            rows += [("duration (s)", duration),
                     ("effective rate (Hz)", float((len(stamps) - 1) / duration) if duration > 0 else float("nan")),
                     ("median interval between frames (ms)", float(np.median(gaps) * 1e3)),
                     ("longest gap between frames (s)", float(gaps.max()))]
    metadata = run.metadata
    source = metadata.get("keypoints", metadata.get("keypoint_source"))
    if isinstance(source, dict):
        rows.append(("2D keypoints", " — ".join(str(source[k]) for k in ("backend", "source") if source.get(k))))
    elif source is not None:
        rows.append(("2D keypoints", source))
    if metadata.get("lifting"):
        rows.append(("3D lifting", metadata["lifting"]))
    rows.append(("output frame", run.frame_name))
    clock = metadata.get("clock")
    if isinstance(clock, dict) and clock.get("output_rate_hz"):
        rows.append(("output rate (Hz)", clock["output_rate_hz"]))
    version = metadata.get("software_version", metadata.get("version"))
    created = metadata.get("created_utc")
    if version or created:
        rows.append(("processed", " ".join(x for x in (f"by handtraj {version}" if version else "", f"on {created}" if created else "") if x)))
    table = _key_value_table(rows)

    hand_rows = []
    for hand, name in enumerate(HAND_NAMES):
        trajectory = run.trajectories.get(name)
        row: list[Any] = [name]
        if trajectory is not None and len(trajectory):
            rate = 1 / float(np.median(np.diff(trajectory.t))) if len(trajectory) > 1 else float("nan")
            row += [len(trajectory), rate, 100.0 * float(trajectory.valid.mean())]
        else:
            row += ["—", "—", "—"]
        if run.keypoints is not None:
            valid = run.keypoints.valid[:, hand]
            row += [len(valid), 100.0 * float(valid.any(axis=1).mean()), 100.0 * float(valid.mean())]
        else:
            row += ["—", "—", "—"]
        hand_rows.append(row)
    hands = _table(["hand", "trajectory samples", "rate (Hz)", "valid samples (%)", "frames", "frames with a 3D hand (%)",
                    "joints in 3D (%)"], hand_rows)
    counts = metadata.get("counts")
    counts_html = ""
    if isinstance(counts, dict) and set(counts) & set(HAND_NAMES):
        counts_html = f"<h3>Processing counts (metadata.json)</h3>{json_section(counts, 200)}"
    return f"<h2>Session</h2>{table}<h3>Per hand</h3>{hands}{counts_html}"


def stills_section(run: ProcessedRun, session, config: VizConfig) -> str:
    if session is None or run.keypoints is None or config.report.stills == 0:
        return ""

    try:
        renderer = OverlayRenderer(run, session, config)
        figures = []
        for position in default_still_positions(renderer, config.report.stills):
            row = renderer.rows_for_positions([position])[0]
            image, problem = renderer.frame(row)
            ok, png = cv2.imencode(".png", image)
            if ok:
                caption = f"frame {position}, t = {run.keypoints.t[row]:.3f} s" + (f" — {problem}" if problem else "")
                figures.append(f"<figure>{_image(png.tobytes(), caption, 'still')}<figcaption>{_e(caption)}</figcaption></figure>")
    except OutputError as exc:
        run.warnings.append(f"overlay stills left out: {exc}")
        return ""
    if not figures:
        return ""
    return ("<h2>Frames</h2><p class='note'>Registered RGB with the 2D keypoints (hollow: not lifted to 3D), each hand's "
            "orientation frame (x red, y green, z blue) and, top right, the 3D skeletons seen from the side.</p>"
            f"<div class='stills'>{''.join(figures)}</div>")


def _truth_in_output_frame(run: ProcessedRun) -> GroundTruth | None:
    truth = run.ground_truth()
    matrix = run.camera_to_frame
    if truth is None or matrix is None or not truth.in_camera_frame:
        return truth
    position = truth.position @ matrix[:3, :3].T + matrix[:3, 3]
    rotation = None if truth.rotation is None else matrix[:3, :3] @ truth.rotation
    return GroundTruth(t=truth.t, position=position, rotation=rotation, keypoints=None, source=truth.source)


def _yaml(data: Any) -> str:
    # JSON first so that numpy scalars and other oddities become plain values
    plain = json.loads(json.dumps(data, default=str))
    return yaml.safe_dump(plain, sort_keys=False, allow_unicode=True, default_flow_style=None, width=110)


def equivalent_command(run: ProcessedRun) -> str | None:
    """The ``tensorpipe process`` command line that reproduces OUT, rebuilt from metadata.json
    (used when the metadata does not record the command itself)."""
    metadata = run.metadata
    session = run.session_path()
    if session is None:
        return None
    words = ["tensorpipe", "process", str(session), "--out", str(run.out_dir)]
    keypoints = metadata.get("keypoints")
    if isinstance(keypoints, dict) and keypoints.get("source") and str(keypoints["source"]) != str(session):
        words += ["--keypoints", str(keypoints["source"])]
    if metadata.get("lifting"):
        words += ["--lifting", str(metadata["lifting"])]
    if metadata.get("device"):
        words += ["--device", str(metadata["device"])]
    if metadata.get("settings") is not None:
        words += ["--config", "settings.yaml"]
    return shlex.join(words)


def command_section(run: ProcessedRun) -> str:
    metadata = run.metadata
    command = metadata.get("command", metadata.get("argv"))
    if isinstance(command, list):
        command = shlex.join(str(c) for c in command)
    settings = metadata.get("settings", metadata.get("config"))
    parts = ["<h2>How this was produced</h2>"]
    if command:
        parts.append(f"<h3>Command</h3><pre>{_e(command)}</pre>")
    else:
        rebuilt = equivalent_command(run)
        if rebuilt:
            parts.append("<h3>Command</h3><p class='note'>Rebuilt from metadata.json (it does not store the command line "
                         "itself); with the settings below saved as settings.yaml it reproduces this output.</p>"
                         f"<pre>{_e(rebuilt)}</pre>")
        else:
            parts.append("<p class='note'>metadata.json records neither the command line nor the session.</p>")
    if settings is not None:
        text = _yaml(settings)
        download = base64.b64encode(text.encode("utf-8")).decode("ascii")
        parts.append(f"<h3>Settings</h3><p class='note'>The complete configuration the processing ran with "
                     f"(<a download='settings.yaml' href='data:text/yaml;base64,{download}'>save as settings.yaml</a>).</p>"
                     f"<pre>{_e(text)}</pre>")
    rest = {k: v for k, v in metadata.items() if k not in ("command", "argv", "settings", "config")}
    parts.append(f"<details><summary>metadata.json (all other entries)</summary><pre>{_e(_yaml(rest))}</pre></details>")
    return "\n".join(parts)


def _embedded_pngs(paths: Iterable[Path], limit: int) -> str:
    images = []
    for path in list(paths)[:limit]:
        try:
            images.append(_image(path.read_bytes(), path.name))
        except OSError as exc:
            images.append(f"<p class='note'>{_e(path)} not readable: {_e(exc)}</p>")
    return "".join(images)


def evaluation_section(run: ProcessedRun, config: VizConfig) -> str:
    """``evaluate``'s own table (table.md) and plots, then every metric of metrics.json."""
    folder = run.out_dir / "evaluation"
    if run.evaluation is None:
        return ("<p><span class='badge none'>not evaluated</span> <span class='note'>run "
                f"<code>tensorpipe evaluate {_e(run.out_dir)} --truth TRUTH.csv</code> when ground truth exists.</span></p>")
    parts = [f"<p class='note'>From {_e(folder / 'metrics.json')}.</p>"]
    table = folder / "table.md"
    if table.is_file():
        try:
            parts.append(markdown_table_html(table.read_text(encoding="utf-8")))
        except OSError as exc:
            run.warnings.append(f"{table} left out: {exc}")
    listed = run.evaluation.get("plots")
    plots_found = ([Path(p) for p in listed if isinstance(p, str)] if isinstance(listed, list)
                   else sorted((folder / "plots").glob("*.png")))
    plots_found = [p if p.is_absolute() or p.exists() else folder / "plots" / p.name for p in plots_found]
    parts.append(_embedded_pngs((p for p in plots_found if p.suffix.lower() == ".png"), config.report.max_plots))
    metrics_html = json_section({k: v for k, v in run.evaluation.items() if k != "plots"}, config.report.max_json_rows)
    if table.is_file():
        parts.append(f"<details><summary>All metrics</summary>{metrics_html}</details>")
    else:
        parts.append(metrics_html)
    return "\n".join(parts)


def robot_section(run: ProcessedRun, config: VizConfig) -> str:
    if run.robot is None:
        return ("<p><span class='badge none'>not computed</span> <span class='note'>run "
                f"<code>tensorpipe robot {_e(run.out_dir)}</code> (the folder with trajectory_*.csv).</span></p>")
    parts = [_verdict(run.robot), f"<p class='note'>From {_e(run.out_dir / 'robot' / 'feasibility.json')}.</p>"]
    png = plots.robot_figure(run.robot, config)
    if png is not None:
        parts.append(_image(png, "robot verdict per sample"))
    parts.append(json_section(run.robot, config.report.max_json_rows))
    return "\n".join(parts)


def build_report_html(run: ProcessedRun, config: VizConfig | None = None, progress: bool = True) -> str:
    """The whole page as one string."""
    config = config or load_viz_config()
    steps = tqdm(total=6, desc="report", unit="part", disable=not progress)
    manifest, session = _session_manifest(run)
    truth = _truth_in_output_frame(run)
    body = [f"<h1>Hand trajectories — {_e(run.session_path().name if run.session_path() else run.out_dir.name)}</h1>",
            f"<div class='sub'>Report written {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')} by handtraj "
            f"{_e(__version__)} from {_e(run.out_dir.resolve())}</div>"]
    body.append(summary_section(run, manifest, session))
    steps.update()
    body.append("<h2>Validity</h2>" + _image(plots.validity_figure(run, config), "validity per hand over time"))
    steps.update()
    truth_note = (f"<p class='note'>Dashed: ground truth from {_e(truth.source)}.</p>" if truth is not None else
                  "<p class='note'>No ground truth for this session.</p>")
    if run.trajectories:
        body.append("<h2>Trajectories</h2>" + truth_note + _image(plots.position_figure(run, config, truth), "positions over time")
                    + _image(plots.path_figure(run, config, truth), "paths"))
        steps.update()
        body.append("<h2>Orientation</h2>" + _image(plots.orientation_figure(run, config, truth), "roll pitch yaw over time"))
    else:
        steps.update()
    steps.update()
    body.append(stills_section(run, session, config))
    body.append(video_section(run, config))
    steps.update()
    body.append("<h2>Evaluation against ground truth</h2>")
    body.append(evaluation_section(run, config))
    body.append("<h2>Robot feasibility</h2>")
    body.append(robot_section(run, config))
    body.append(command_section(run))
    processing_warnings = run.metadata.get("warnings")
    if isinstance(processing_warnings, list) and processing_warnings:
        run.warnings[:0] = [f"processing: {w}" for w in processing_warnings]
    if run.warnings:
        body.append("<h2>Notes</h2><ul class='warn'>" + "".join(f"<li>{_e(w)}</li>" for w in run.warnings) + "</ul>")
    steps.update()
    steps.close()
    title = _e(f"handtraj report — {run.out_dir.name}")
    page = _with_contents("".join(body))
    return (f"<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'><title>{title}</title>"
            f"<meta name='viewport' content='width=device-width, initial-scale=1'><style>{CSS}</style></head>"
            f"<body><main>{page}</main></body></html>\n")


def _with_contents(body: str) -> str:
    """Give every ``<h2>`` an id and put a table of contents after the title block."""
    import re

    entries = []

    def anchor(match: "re.Match[str]") -> str:
        text = match.group(1)
        ident = f"s{len(entries) + 1}-" + re.sub(r"[^a-z0-9]+", "-", html.unescape(re.sub("<[^>]+>", "", text)).lower()).strip("-")
        entries.append((ident, text))
        return f"<h2 id='{ident}'>{text}</h2>"

    body = re.sub(r"<h2>(.*?)</h2>", anchor, body)
    toc = ("<nav class='toc'><b>Contents</b><ol>" + "".join(f"<li><a href='#{i}'>{t}</a></li>" for i, t in entries)
           + "</ol></nav>")
    cut = body.find("</div>") + len("</div>") if "<div class='sub'>" in body else 0
    return body[:cut] + toc + body[cut:]


def video_section(run: ProcessedRun, config: VizConfig) -> str:
    """``OUT/render/overlay.mp4`` (``tensorpipe render``) playable in the page: embedded when it is
    at most ``report.max_video_mb``, else linked (relative to the report)."""
    path = run.out_dir / "render" / "overlay.mp4"
    if not path.is_file():
        return ("<h2>Video</h2><p><span class='badge none'>not rendered</span> <span class='note'>run "
                "<code>tensorpipe render</code> first to have the overlay video here.</span></p>")
    size_mb = path.stat().st_size / 1e6
    if size_mb <= config.report.max_video_mb:
        source = "data:video/mp4;base64," + base64.b64encode(path.read_bytes()).decode("ascii")
        where = f"embedded ({size_mb:.1f} MB)"
    else:
        source = "render/overlay.mp4"
        where = f"linked, {size_mb:.1f} MB is over report.max_video_mb = {config.report.max_video_mb:g} MB"
    return (f"<h2>Video</h2><video class='overlay' controls preload='metadata' src='{_e(source)}'></video>"
            f"<p class='note'>Overlay video from <code>tensorpipe render</code>, each frame at its recorded time; {_e(where)}.</p>")


def write_report(out_dir: str | Path, path: str | Path | None = None, *, config: VizConfig | None = None,
                 progress: bool = True, force: bool = False) -> Path:
    """Write the report of processing output ``out_dir`` to ``OUT/report.html`` (or ``path``); returns its path.

    ``force`` replaces a report an earlier ``report`` wrote; a file it did not write is never
    replaced (``output_guard``).

    Raises:
        VizInputError: ``out_dir`` is not a readable processing output folder.
        OutputGuardError: the file must not be replaced, or the disk is full (nothing written).
    """
    run = load_run(out_dir)
    page = build_report_html(run, config, progress)
    path = Path(path) if path is not None else Path(out_dir) / "report.html"
    return write_owned_file(path, page.encode("utf-8"), "report", force=force, source=out_dir)
