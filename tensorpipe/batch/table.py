"""The combined table of a batch: one row per session and hand (one row for a failed session).

Written as ``OUT/batch.csv`` and ``OUT/batch.md``. Rows are sorted by session name and hand, so
the table does not depend on the order in which workers finished; only ``time_s`` (wall seconds
the session took when it was processed) differs from one run to the next.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Any, Iterable

COLUMNS = ("session", "hand", "status", "run", "frames", "samples", "valid_fraction", "position_rmse_mm",
           "position_p95_mm", "orientation_error_deg", "time_s", "reason")
#: column -> (result key inside a hand's entry, format)
_HAND_VALUES = {"samples": ("samples", "{:d}"), "valid_fraction": ("valid_fraction", "{:.4f}"),
                "position_rmse_mm": ("position_rmse_mm", "{:.2f}"), "position_p95_mm": ("position_p95_mm", "{:.2f}"),
                "orientation_error_deg": ("orientation_mean_deg", "{:.2f}")}


def _cell(value: Any, fmt: str) -> str:
    if value is None or (isinstance(value, float) and value != value):
        return ""
    return fmt.format(value)


def table_rows(results: Iterable[dict[str, Any]]) -> list[dict[str, str]]:
    """Rows of the combined table (strings, keyed by :data:`COLUMNS`).

    ``run`` is ``processed`` or ``unchanged`` (skipped: inputs and settings as in the stored run,
    whose result the row repeats). ``orientation_error_deg`` is the mean orientation error with
    the constant offset removed; the error columns are empty when the session was not evaluated.
    """
    rows = []
    for result in sorted(results, key=lambda r: r["name"]):
        base = {"session": result["name"], "status": result["status"], "run": result.get("run", "processed"),
                "frames": _cell(result.get("frames"), "{:d}"), "time_s": _cell(result.get("time_s"), "{:.2f}"),
                "reason": (result.get("reason") or "").replace("\n", " ")}
        hands = result.get("hands") or {}
        if not hands:
            rows.append({**{c: "" for c in COLUMNS}, **base})
            continue
        for hand in ("left", "right"):
            if hand not in hands:
                continue
            row = {c: "" for c in COLUMNS}
            row.update(base, hand=hand)
            for column, (key, fmt) in _HAND_VALUES.items():
                row[column] = _cell(hands[hand].get(key), fmt)
            rows.append(row)
    return rows


def format_csv(rows: list[dict[str, str]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def format_markdown(rows: list[dict[str, str]]) -> str:
    sessions = {r["session"] for r in rows}
    failed = {r["session"] for r in rows if r["status"] == "failed"}
    lines = [f"# Batch: {len(sessions)} session(s), {len(sessions) - len(failed)} ok, {len(failed)} failed", "",
             "valid_fraction = valid output samples / all; errors after alignment with the ground truth "
             "(orientation with the constant offset removed); time = wall seconds of the session's run.", "",
             "| " + " | ".join(COLUMNS) + " |",
             "|" + "|".join("---:" if c in _HAND_VALUES or c in ("frames", "time_s") else "---" for c in COLUMNS) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(row[c].replace("|", "\\|") for c in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def write_tables(out: str | Path, results: Iterable[dict[str, Any]]) -> tuple[Path, Path]:
    """Write ``OUT/batch.csv`` and ``OUT/batch.md`` (each atomically) and return their paths."""
    out = Path(out)
    rows = table_rows(results)
    paths = []
    for name, text in (("batch.csv", format_csv(rows)), ("batch.md", format_markdown(rows))):
        path = out / name
        tmp = path.with_name(name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
        paths.append(path)
    return paths[0], paths[1]
