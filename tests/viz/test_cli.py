from __future__ import annotations

import pytest

from handtraj.tensorpipe.cli import main


def test_report_command(processed, capsys):
    assert main(["report", str(processed)]) == 0
    assert (processed / "report.html").is_file()
    assert "file://" in capsys.readouterr().out


def test_render_command_stills(processed, capsys):
    assert main(["render", str(processed), "-f", "1", "--stills-only"]) == 0
    assert (processed / "render" / "frame_000001.png").is_file()


def test_view_command_prints_how_to_open(processed, capsys):
    pytest.importorskip("rerun")
    assert main(["view", str(processed), "--every", "4", "--depth-every", "2"]) == 0
    out = capsys.readouterr().out
    assert "rerun " in out and (processed / "recording.rrd").is_file()


def test_user_errors_are_messages(tmp_path, capsys):
    assert main(["report", str(tmp_path / "absent")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_named_output_is_not_replaced_without_force(processed, tmp_path, capsys):
    target = tmp_path / "mine.html"
    target.write_text("keep me")
    assert main(["report", str(processed), "-o", str(target)]) == 1
    assert target.read_text() == "keep me" and "--force" in capsys.readouterr().err
    # A file the report did not write is the user's: not replaced even with --force (issue 16).
    assert main(["report", str(processed), "-o", str(target), "--force"]) == 1
    assert target.read_text() == "keep me" and "was not written by tensorpipe" in capsys.readouterr().err
    ours = tmp_path / "ours.html"
    assert main(["report", str(processed), "-o", str(ours)]) == 0
    assert main(["report", str(processed), "-o", str(ours), "--force"]) == 0
    assert ours.read_text().startswith("<!DOCTYPE html>")


def test_bad_config_is_a_message(processed, tmp_path, capsys):
    config = tmp_path / "viz.yaml"
    config.write_text("render:\n  scale: 0\n")
    assert main(["report", str(processed), "--config", str(config)]) == 1
    assert "render.scale" in capsys.readouterr().err


def test_report_and_render_keep_a_users_files(processed, capsys):
    (processed / "report.html").write_text("my report")
    assert main(["report", str(processed), "--force"]) == 1
    assert (processed / "report.html").read_text() == "my report"
    assert "report.html exists and was not written by tensorpipe" in capsys.readouterr().err
    (processed / "render").mkdir()
    (processed / "render" / "frame_000001.png").write_bytes(b"mine")
    assert main(["render", str(processed), "-f", "1", "--stills-only", "--force"]) == 1
    assert (processed / "render" / "frame_000001.png").read_bytes() == b"mine"
    assert not [p for p in (processed / "render").iterdir() if p.name.startswith(".")]  # no staging left
    (processed / "render" / "frame_000001.png").unlink()
    assert main(["render", str(processed), "-f", "1", "--stills-only"]) == 0
    assert main(["render", str(processed), "-f", "1", "--stills-only"]) == 1  # its own file: --force needed
    assert "--force" in capsys.readouterr().err
    assert main(["render", str(processed), "-f", "1", "--stills-only", "--force"]) == 0


def test_report_disk_full_names_the_file_and_leaves_nothing(processed, monkeypatch, capsys):
    import errno
    from pathlib import Path

    real = Path.write_bytes

    def full(self, data):
        real(self, data[:10])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", full)
    assert main(["report", str(processed)]) == 1
    err = capsys.readouterr().err
    assert "report.html: No space left on device" in err and "Traceback" not in err
    assert not (processed / "report.html").exists()
    assert not [p for p in processed.iterdir() if p.name.startswith(".tensorpipe-staging")]
