"""``tensorpipe batch``: resume, failures, the combined table, pool and Ray against one after another."""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
from pathlib import Path

import pytest

from handtraj.tensorpipe.batch.cli import run_batch
from handtraj.tensorpipe.batch.plan import Settings, expand_sources, plan_jobs, unique_names
from handtraj.tensorpipe.cli import main


def _table(path: Path, drop_time: bool = True) -> list[dict[str, str]]:
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    if drop_time:
        for row in rows:
            row.pop("time_s")
    return rows


def _csv_bytes(out: Path) -> dict[str, bytes]:
    """Every per-session CSV under a batch folder, and batch.csv without its time column."""
    files = {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.glob("*/**/*.csv"))}
    buffer = io.StringIO()
    rows = list(csv.reader(io.StringIO((out / "batch.csv").read_text())))
    column = rows[0].index("time_s")
    csv.writer(buffer, lineterminator="\n").writerows([r[:column] + r[column + 1:] for r in rows])
    files["batch.csv without time_s"] = buffer.getvalue().encode()
    return files


def test_sources_from_folders_list_files_and_globs(tmp_path, sessions):
    listing = tmp_path / "list.txt"
    listing.write_text("# lab sessions\nlab/s2\n\nlab/missing  # gone\n")
    found = expand_sources([sessions[0], listing, str(tmp_path / "lab" / "s*"), tmp_path / "lab"])
    paths = [p.resolve() for p, problem in found if problem is None]
    assert paths == [s.resolve() for s in (sessions[0], sessions[1], sessions[2])]  # duplicates dropped
    problems = [problem for _, problem in found if problem]
    assert any("line 4" in p and "does not exist" in p for p in problems)
    assert any("is not a session folder" in p and "/*" in p for p in problems)
    assert unique_names([Path("a/s1"), Path("b/s1"), Path("b/s2")])[2] == "s2"
    first, second, _ = unique_names([Path("a/s1"), Path("b/s1"), Path("b/s2")])
    assert first != second and first.startswith("s1-") and second.startswith("s1-")


def test_resume_skips_unchanged_and_redoes_on_change(tmp_path, sessions):
    out = tmp_path / "out"
    results, csv_path, _ = run_batch(sessions[:2], out, workers=1)
    assert [r["run"] for r in results] == ["processed", "processed"]
    first = _table(csv_path, drop_time=False)
    written = {s.name: (out / s.name / "trajectory_left.csv").stat().st_mtime_ns for s in sessions[:2]}

    results, csv_path, _ = run_batch(sessions[:2], out, workers=1)
    assert [r["run"] for r in results] == ["unchanged", "unchanged"]
    assert [{k: v for k, v in r.items() if k != "run"} for r in _table(csv_path, drop_time=False)] == \
        [{k: v for k, v in r.items() if k != "run"} for r in first]  # the stored rows, time included
    assert {s.name: (out / s.name / "trajectory_left.csv").stat().st_mtime_ns for s in sessions[:2]} == written

    # an input file of s1 changes (a newer modification time): s1 again, s2 still skipped
    depth = next((sessions[0] / "frames").rglob("*.npy"))
    os.utime(depth, ns=(depth.stat().st_atime_ns, depth.stat().st_mtime_ns + 10**9))
    results, _, _ = run_batch(sessions[:2], out, workers=1)
    assert {r["name"]: r["run"] for r in results} == {"s1": "processed", "s2": "unchanged"}

    # other settings: both again, and the stamp records them
    results, _, _ = run_batch(sessions[:2], out, Settings(lifting="naive"), workers=1)
    assert [r["run"] for r in results] == ["processed", "processed"]
    stamp = json.loads((out / "s2.batch.json").read_text())
    assert stamp["status"] == "ok" and stamp["settings"]["process"]["lifting"]["method"] == "naive"
    assert json.loads((out / "s2" / "metadata.json").read_text())["lifting"] == "naive"


def test_failed_session_reported_and_the_others_processed(tmp_path, sessions):
    broken = sessions[1]
    depth = next((broken / "frames").rglob("*.npy"))
    (broken / "frames.csv").write_text("index,timestamp_s,rgb,depth\n0,abc,,x.npy\n")  # unreadable timestamps
    out = tmp_path / "out"
    code = main(["batch", str(sessions[0]), str(broken), str(tmp_path / "nowhere"), str(sessions[2]),
                 "--out", str(out), "--workers", "1", "--no-progress"])
    assert code == 1
    rows = _table(out / "batch.csv")
    by_session = {}
    for row in rows:
        by_session.setdefault(row["session"], []).append(row)
    assert [r["status"] for r in by_session["s1"]] == ["ok", "ok"]
    assert [r["status"] for r in by_session["s3"]] == ["ok", "ok"]
    (bad,) = by_session["s2"]
    assert bad["status"] == "failed" and "has no frames" in bad["reason"]
    (missing,) = by_session["nowhere"]
    assert missing["status"] == "failed" and "does not exist" in missing["reason"]
    assert json.loads((out / "s2.batch.json").read_text())["status"] == "failed"
    assert depth.exists()

    # a failed session is tried again next time, the good ones are skipped
    results, _, _ = run_batch([sessions[0], broken], out, workers=1)
    assert {r["name"]: (r["status"], r["run"]) for r in results} == {"s1": ("ok", "unchanged"),
                                                                     "s2": ("failed", "processed")}


def test_never_writes_over_data_it_did_not_write(tmp_path, sessions):
    out = tmp_path / "out"
    (out / "s1").mkdir(parents=True)
    (out / "s1" / "notes.txt").write_text("mine")
    results, _, _ = run_batch(sessions[:2], out, workers=1)
    assert {r["name"]: r["status"] for r in results} == {"s1": "failed", "s2": "ok"}
    assert "batch did not write" in results[0]["reason"]
    assert (out / "s1" / "notes.txt").read_text() == "mine"
    with pytest.raises(Exception, match="config"):
        plan_jobs(sessions[:1], out, Settings(config=str(tmp_path / "missing.yaml")))


def test_table_matches_each_sessions_metadata(tmp_path, sessions):
    out = tmp_path / "out"
    run_batch(sessions[:1], out, workers=1)
    metadata = json.loads((out / "s1" / "metadata.json").read_text())
    rows = _table(out / "batch.csv")
    assert [(r["session"], r["hand"]) for r in rows] == [("s1", "left"), ("s1", "right")]
    for row in rows:
        counts = metadata["counts"][row["hand"]]
        assert row["status"] == "ok" and row["run"] == "processed"
        assert row["frames"] == str(metadata["counts"]["frames"])
        assert row["samples"] == str(counts["samples"])
        assert float(row["valid_fraction"]) == pytest.approx(counts["valid_fraction"], abs=5e-5)
        assert row["position_rmse_mm"] == row["orientation_error_deg"] == ""  # not evaluated
    markdown = (out / "batch.md").read_text()
    assert markdown.startswith("# Batch: 1 session(s), 1 ok, 0 failed")
    assert markdown.count("| s1 |") == 2


def test_evaluated_sessions_have_their_errors_in_the_table(tmp_path):
    from handtraj.tensorpipe.simulate import load_simulation_config, simulate_session

    config = load_simulation_config(overrides={"motion": "periodic", "hands": 2, "duration_s": 2.0, "seed": 3})
    simulation = simulate_session(tmp_path / "sim", config)
    out = tmp_path / "out"
    settings = Settings(evaluate=True, detect="openpose-json", keypoints="openpose_json")
    results, csv_path, _ = run_batch([tmp_path / "sim"], out, settings, workers=1)
    assert results[0]["evaluated"], results
    assert (tmp_path / "sim" / "keypoints" / "openpose-json.npz").is_file()  # the detect step's store
    assert json.loads((out / "sim" / "metadata.json").read_text())["keypoints"]["backend"] == "openpose-json"
    # the store the detector wrote into the session does not make the session look changed
    assert run_batch([tmp_path / "sim"], out, settings, workers=1)[0][0]["run"] == "unchanged"
    metrics = json.loads((out / "sim" / "evaluation" / "metrics.json").read_text())
    for row in _table(csv_path):
        hand = metrics["hands"][row["hand"]]
        assert float(row["position_rmse_mm"]) == pytest.approx(hand["position"]["rmse_mm"], abs=0.006)
        assert float(row["orientation_error_deg"]) == pytest.approx(
            hand["orientation"]["offset_removed"]["mean_deg"], abs=0.006)
    assert simulation.vicon_csv == tmp_path / "sim" / "ground_truth" / "vicon.csv"


def test_pool_writes_the_same_bytes_as_one_after_another(tmp_path, sessions):
    serial, pooled = tmp_path / "serial", tmp_path / "pool"
    run_batch(sessions, serial, workers=1)
    results, _, _ = run_batch(sessions, pooled, workers=2)
    assert all(r["status"] == "ok" for r in results)
    assert _csv_bytes(pooled) == _csv_bytes(serial)
    assert len(_csv_bytes(serial)) == 2 * len(sessions) + 1


def test_ray_writes_the_same_bytes_as_one_after_another(tmp_path, sessions):
    pytest.importorskip("ray")
    serial, on_ray = tmp_path / "serial", tmp_path / "ray"
    run_batch(sessions[:2], serial, workers=1)
    results, _, _ = run_batch(sessions[:2], on_ray, workers=2, use_ray=True)
    assert all(r["status"] == "ok" for r in results), results
    assert _csv_bytes(on_ray) == _csv_bytes(serial)
