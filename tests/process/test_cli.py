"""`tensorpipe process` through the real command group: output, summary, errors without tracebacks."""

from __future__ import annotations

from click.testing import CliRunner

from handtraj.tensorpipe.cli import cli, main
from handtraj.tensorpipe.process import outputs


def test_process_command_writes_and_summarises(session_dir, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["process", str(session_dir), "--out", str(out), "--lifting", "itp-sweep", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "left" in result.output and "valid" in result.output and "bone lengths" in result.output
    meta = outputs.read_metadata(out)
    assert meta["lifting"] == "itp-sweep" and meta["settings"]["lifting"]["method"] == "itp-sweep"


def test_process_command_preset_and_config(session_dir, tmp_path):
    config = tmp_path / "mine.yaml"
    config.write_text("upsample:\n  rate_hz: 50\nfilter:\n  zero_phase: false\n")
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["process", str(session_dir), "--out", str(out), "--config", str(config),
                                      "--preset", "thesis_grasp", "--no-progress"])
    assert result.exit_code == 0, result.output
    meta = outputs.read_metadata(out)
    assert meta["clock"]["output_rate_hz"] == 50 and meta["settings"]["filter"]["zero_phase"] is False


def test_process_command_user_errors_are_messages(session_dir, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("filter:\n  method: butterworth\n  cutoff_hz: 9\n")
    code = main(["process", str(session_dir), "--out", str(tmp_path / "o"), "--config", str(bad)])
    err = capsys.readouterr().err
    assert code == 1 and "Nyquist" in err and "Traceback" not in err
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("x")
    code = main(["process", str(session_dir), "--out", str(busy)])
    assert code == 1 and "--force" in capsys.readouterr().err
    code = main(["process", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o2")])
    assert code == 1 and "nowhere" in capsys.readouterr().err


def test_process_runs_at_the_asked_thread_count_and_restores_it(session_dir, tmp_path, monkeypatch):
    import torch

    from handtraj.tensorpipe.process import pipeline

    seen = []
    real = pipeline.lift_measured

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "lift_measured", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for threads in ("1", "2"):
            result = CliRunner().invoke(cli, ["process", str(session_dir), "--out", str(tmp_path / threads), "--lifting",
                                              "naive", "--no-progress", "--threads", threads])
            assert result.exit_code == 0, result.output
            assert torch.get_num_threads() == 2
        assert seen == [1, 2]
    finally:
        torch.set_num_threads(before)
