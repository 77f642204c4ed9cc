from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import tempfile

import pytest

from handtraj.tensorpipe.viz.report import json_section, write_report


def _h2(heading: str) -> str:
    """Pattern of a section heading (each has an id for the table of contents)."""
    return r"<h2 id='[^']+'>" + re.escape(heading) + "</h2>"


def _section(page: str, heading: str) -> str:
    return re.split(_h2(heading), page)[1].split("<h2")[0]


def test_report_has_every_section(processed):
    path = write_report(processed, progress=False)
    assert path == processed / "report.html"
    page = path.read_text()
    for heading in ("Session", "Validity", "Trajectories", "Orientation", "Frames", "Evaluation against ground truth",
                    "Robot feasibility", "How this was produced"):
        assert re.search(_h2(heading), page), heading
        assert re.search(r"<nav class='toc'>.*<a href='#[^']+'>" + re.escape(heading) + "</a>", page), heading
    # the command, rebuilt from metadata.json, and the complete settings
    assert f"tensorpipe process {processed.parent / 'session'} --out {processed}" in page
    assert "--lifting itp" in page and "orientation_keypoints: [0, 9, 12]" in page
    assert "feasible: no" in page and "joint_limit" in page
    assert "<b>Normalised MSE</b>" in page and "14.3" in page  # evaluate's own table
    assert "thesis.normalised_mse" in page  # every metric, per hand
    assert "extra_key.anything" in page  # keys the report does not know are shown, not dropped
    assert "per_sample" not in _section(page, "Robot feasibility")  # no per-sample dump
    assert "processing: the right hand is lost for 2 frames" in page
    # validity, positions, paths, orientation, evaluate's plot, robot verdicts + 3 stills
    assert page.count("data:image/png;base64,") == 6 + 3


def test_report_is_self_contained(processed):
    page = write_report(processed, progress=False).read_text()
    assert not re.search(r"""(src|href)=["'](?!data:|#)""", page)
    assert "<link" not in page and "<script" not in page


def test_report_without_evaluation_robot_or_session(processed_bare):
    shutil.rmtree(processed_bare.parent / "session")
    page = write_report(processed_bare, progress=False).read_text()
    assert "not evaluated" in page and "not computed" in page
    assert f"tensorpipe robot {processed_bare}</code>" in page  # the folder to run it on, not "."
    assert not re.search(_h2("Frames"), page) and "does not exist" in page  # the missing session is said, not hidden
    assert re.search(_h2("Trajectories"), page)


def test_report_never_touches_the_inputs(processed):
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in processed.rglob("*") if p.is_file()}
    write_report(processed, progress=False)
    after = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in before}
    assert before == after


def test_json_section_shapes():
    """Per-hand results become a metric x hand table; lists of records their own table; all escaped."""
    html = json_section({"left": {"a": 1.0}, "right": {"a": 2.0, "b": {"c": "<x>"}}, "events": [{"t": 1, "what": "w"}]}, 50)
    assert "<th>unit</th><th>left</th><th>right</th>" in html and "b.c" in html and "&lt;x&gt;" in html and "<x>" not in html
    assert "<h3>events (1)</h3>" in html
    many = json_section({"values": {str(i): i for i in range(30)}}, 10)
    assert "20 more rows not shown" in many


def test_unexpected_json_layout_is_a_note(processed):
    (processed / "robot" / "feasibility.json").write_text(json.dumps([1, 2, 3]))
    page = write_report(processed, progress=False).read_text()
    assert "not computed" in page and "expected a JSON object" in page


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="Chromium not installed (Debian: apt-get install chromium)")
def test_report_renders_in_headless_chromium(processed, tmp_path):
    import cv2

    page = write_report(processed, progress=False)
    shot = tmp_path / "report.png"
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                        "--disable-background-networking", "--disable-component-update", "--disable-sync",
                        f"--user-data-dir={profile}", f"--screenshot={shot}", "--window-size=1280,2000",
                        page.resolve().as_uri()], check=True, capture_output=True, timeout=120)
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (2000, 1280)
    # the page drew something: text, tables and plots, not one flat colour
    assert image.std() > 20
    top = image[:200]
    assert (top.mean(axis=2) < 80).sum() > 500  # dark heading text at the top


def test_every_number_has_a_unit_and_no_raw_json(processed):
    page = write_report(processed, progress=False).read_text()
    for heading in ("Evaluation against ground truth", "Robot feasibility"):
        section = _section(page, heading)
        # key/value tables: item | value | unit; per-hand tables: metric | unit | left | right
        for row in re.findall(r"<tr><th>[^<]*</th><td class=\"num\">[^<]*</td><td class='unit'>([^<]*)</td>", section):
            assert row.strip(), heading
        for table in re.findall(r"<table><thead><tr><th>metric</th><th>unit</th>.*?</table>", section, re.S):
            for cells in re.findall(r"<tr><td>([^<]*)</td><td>([^<]*)</td>((?:<td class=\"num\">.*?</td>)+)</tr>", table):
                assert cells[1].strip(), cells[0]
        assert not re.search(r"[{\[]&quot;|\{\"", section)  # no JSON text
    assert "<nav class='toc'>" in page


def test_rendered_video_plays_inside_the_report(processed):
    pytest.importorskip("av")
    from handtraj.tensorpipe.viz.overlay_video import render_video

    render_video(processed, progress=False)
    page = write_report(processed, progress=False).read_text()
    assert re.search(r"<video class='overlay' controls preload='metadata' src='data:video/mp4;base64,", page)
    assert re.search(_h2("Video"), page)


@pytest.mark.skipif(_chromium() is None, reason="Chromium not installed (Debian: apt-get install chromium)")
def test_rendered_video_decodes_in_headless_chromium(processed, tmp_path):
    """The MP4 `render` writes (H.264, yuv420p) is one Chromium decodes; mp4v was not."""
    pytest.importorskip("av")
    from handtraj.tensorpipe.viz.overlay_video import render_video

    video = render_video(processed, progress=False).video
    probe = video.parent / "probe.html"
    probe.write_text(
        "<html><body><video id='v' src='overlay.mp4' muted></video><div id='out'>pending</div><script>"
        "const v = document.getElementById('v'); const out = document.getElementById('out');"
        "v.addEventListener('loadeddata', () => { out.textContent = 'decoded ' + v.videoWidth + 'x' + v.videoHeight; });"
        "v.addEventListener('error', () => { out.textContent = 'error ' + (v.error && v.error.code); });"
        "</script></body></html>")
    with tempfile.TemporaryDirectory() as profile:
        result = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                                 "--allow-file-access-from-files", "--virtual-time-budget=10000",
                                 f"--user-data-dir={profile}", "--dump-dom", probe.resolve().as_uri()],
                                capture_output=True, text=True, timeout=120)
    status = re.search(r"<div id=\"out\">([^<]*)</div>", result.stdout)
    assert status and status.group(1).startswith("decoded "), (status and status.group(1), result.stderr[-500:])
