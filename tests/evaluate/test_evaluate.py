"""End to end: synthetic ground truth with a known offset, rotation, translation and scale."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.evaluate import metrics
from handtraj.tensorpipe.evaluate.cli import evaluate
from handtraj.tensorpipe.evaluate.evaluation import evaluate_output
from handtraj.tensorpipe.process.outputs import read_trajectory_csv as read_trajectory
from handtraj.tensorpipe.evaluate.tum import write_tum

from .synthetic_truth import Truth, hand_position, hand_rotation, make_case

CAMERA_TO_VICON = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
TRANSLATION = np.array([0.32, 2.75, 1.22])


def truth(offset=1.737, scale=1.0):
    return Truth(offset_s=offset, rotation=CAMERA_TO_VICON, translation=TRANSLATION, scale=scale)


def test_recovers_offset_rotation_translation_scale(tmp_path):
    known = truth(offset=2.137, scale=1.08)
    out, vicon = make_case(tmp_path, known, gap_rows=range(200, 230), invalid_rows=range(40, 46))
    report = evaluate_output(out, vicon, estimate_scale=True, plots_dir=False)
    assert report["clock"]["offset_s"] == pytest.approx(2.137, abs=2e-3)
    assert report["warnings"] == []
    frame = report["frame"]
    assert frame["scale"] == pytest.approx(1.08, abs=1e-4)
    np.testing.assert_allclose(np.array(frame["rotation"]), CAMERA_TO_VICON, atol=1e-4)
    np.testing.assert_allclose(frame["translation_m"], TRANSLATION, atol=2e-4)
    for hand in ("left", "right"):
        entry = report["hands"][hand]
        assert entry["position"]["rmse_mm"] < 0.5
        assert entry["orientation"]["raw"]["mean_deg"] < 0.1  # segments are exactly our hand frames
        assert entry["thesis"]["normalised_mse"] < 1e-4
        assert entry["dtw"]["mean_mm"] < 1.0
        # truth spans 14 + 2.137 + 1.5 s; we cover 14 s minus 6 invalid samples
        assert entry["coverage"] == pytest.approx((14 - 6 / 15) / (14 + 2.137 + 1.5), abs=0.01)
        assert entry["coverage_within_our_span"] == pytest.approx((14 - 6 / 15) / 14, abs=0.01)
    written = json.loads((out / "evaluation" / "metrics.json").read_text())
    assert written["clock"]["offset_s"] == report["clock"]["offset_s"]
    assert "Normalised MSE" in (out / "evaluation" / "table.md").read_text()


def test_rigid_registration_reports_scale_error_as_residual(tmp_path):
    out, vicon = make_case(tmp_path, truth(scale=1.1), hands=("right",))
    rigid = evaluate_output(out, vicon, plots_dir=False, write=False)
    scaled = evaluate_output(out, vicon, estimate_scale=True, plots_dir=False, write=False)
    assert rigid["frame"]["scale"] == 1.0
    assert rigid["hands"]["right"]["position"]["rmse_mm"] > 5
    assert scaled["hands"]["right"]["position"]["rmse_mm"] < 0.5


def test_known_transform_and_fixed_offset(tmp_path):
    out, vicon = make_case(tmp_path, truth(), hands=("right",))
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = CAMERA_TO_VICON, TRANSLATION
    path = tmp_path / "camera_to_vicon.json"
    path.write_text(json.dumps({"matrix": matrix.tolist()}))
    report = evaluate_output(out, vicon, time_offset_s=1.737, transform_path=path, plots_dir=False, write=False)
    assert report["clock"] == {"method": "given", "offset_s": 1.737}
    assert report["frame"]["method"] == "given"
    assert report["hands"]["right"]["position"]["rmse_mm"] < 0.5


def test_hand_frame_from_markers_when_no_segments(tmp_path):
    out, vicon = make_case(tmp_path, truth(), hands=("right",), segments=False, hand_markers=True)
    report = evaluate_output(out, vicon, plots_dir=False, write=False)
    entry = report["hands"]["right"]
    assert entry["orientation_source"] == "markers RWRB/RFIN/RWRA"
    assert entry["orientation"]["raw"]["mean_deg"] < 0.1


def test_tum_ground_truth(tmp_path):
    known = truth(offset=0.9)
    out, _ = make_case(tmp_path, known, hands=("right",))
    t = np.arange(0, 16, 1 / 100)
    R = hand_rotation(t - 0.9, "right")
    q = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    gt = write_tum(tmp_path / "gt.txt", t, hand_position(t - 0.9, "right"), q)
    report = evaluate_output(out, gt, plots_dir=False, write=False)
    assert report["truth_format"] == "tum"
    assert report["clock"]["offset_s"] == pytest.approx(0.9, abs=2e-3)
    assert report["hands"]["right"]["orientation"]["raw"]["mean_deg"] < 0.1


def leather_markers(motion_t):
    """A flat 2 x 5 grid carried rigidly by the right hand (grid corner LEA5 at the hand)."""
    p = hand_position(motion_t, "right")
    R = hand_rotation(motion_t, "right")
    markers = {}
    for k in range(5):
        for row in range(2):
            local = np.array([0.02, -0.09 * (4 - k), 0.1 * row])  # rows along -y, columns along z
            markers[f"LEA{k + 1 + 5 * row}"] = (p + np.einsum("fij,j->fi", R, local)) * 1000.0
    return markers


def test_leather_orientation_written_and_compared(tmp_path):
    out, vicon = make_case(tmp_path, truth(), hands=("right",), leather=leather_markers)
    report = evaluate_output(out, vicon, plots_dir=tmp_path / "plots")
    leather = report["leather"]["right"]
    disagreement = leather["disagreement_with_hand"]
    # a rigidly carried sheet: a constant rotation between hand and surface frames, nothing else
    assert disagreement["offset_removed"]["max_deg"] < 0.1
    assert disagreement["raw"]["mean_deg"] > 10
    csv = read_trajectory(out / "evaluation" / "trajectory_leather_right.csv")
    assert csv.valid.mean() > 0.95
    ours = read_trajectory(out / "trajectory_right.csv")
    np.testing.assert_allclose(csv.t, ours.t)
    # in our (camera) frame, the surface frame is hand frame times a constant
    relative = np.swapaxes(ours.rotation_matrices(), 1, 2) @ csv.rotation_matrices()
    ok = csv.valid
    spread = metrics.geodesic_angles_deg(relative[ok], np.broadcast_to(relative[ok][0], relative[ok].shape))
    assert np.nanmax(spread) < 0.1
    np.testing.assert_allclose(csv.position[ok], ours.position[ok], atol=1e-6)  # thesis 5.3: our positions
    assert {p.split("/")[-1] for p in report["plots"]} >= {"positions_right.png", "gradients_right.png", "paths_3d.png",
                                                          "orientation_error_right.png"}


def test_leather_positions_from_the_grasp_marker(tmp_path):
    from handtraj.tensorpipe.evaluate.config import load_evaluate_config

    out, vicon = make_case(tmp_path, truth(), hands=("right",), leather=leather_markers)
    config = load_evaluate_config(overrides={"leather": {"position": "marker"}})
    evaluate_output(out, vicon, config=config, plots_dir=False)
    csv = read_trajectory(out / "evaluation" / "trajectory_leather_right.csv")
    ours = read_trajectory(out / "trajectory_right.csv")
    ok = csv.valid & ours.valid
    # LEA5 sits 2 cm along the hand's x axis from the hand position
    np.testing.assert_allclose(np.linalg.norm(csv.position[ok] - ours.position[ok], axis=1), 0.02, atol=1e-4)


def test_thesis_gradient_mse_is_blind_to_absolute_errors():
    """Thesis eq. 5.1-5.3 compare gradients only: a constant 5 cm error scores a perfect 0, which
    is why the absolute RMSE after alignment is reported beside it."""
    t = np.arange(0, 10, 1 / 15)
    gt = hand_position(t, "right")
    shifted = gt + [0.05, 0, 0]
    valid = np.ones(len(t), bool)
    assert metrics.thesis_gradient_metrics(gt, shifted, valid)["mse"] == pytest.approx(0, abs=1e-20)
    assert metrics.position_errors_mm(gt, shifted, valid)["rmse_mm"] == pytest.approx(50)


def test_thesis_unaligned_clocks_inflate_the_gradient_mse(tmp_path):
    """The thesis shifted curves by eye; 0.2 s of lag alone makes the normalised MSE several times
    that of the aligned trajectory — the estimated offset removes it."""
    out, vicon = make_case(tmp_path, truth(offset=1.0), hands=("right",), noise_m=0.001)
    aligned = evaluate_output(out, vicon, plots_dir=False, write=False)
    lagged = evaluate_output(out, vicon, time_offset_s=1.2, plots_dir=False, write=False)
    assert aligned["clock"]["offset_s"] == pytest.approx(1.0, abs=0.01)
    assert lagged["hands"]["right"]["thesis"]["normalised_mse"] > 3 * aligned["hands"]["right"]["thesis"]["normalised_mse"]


def test_cli_table_json_and_errors(tmp_path):
    out, vicon = make_case(tmp_path, truth(), hands=("left", "right"))
    runner = CliRunner()
    result = runner.invoke(evaluate, [str(out), "--truth", str(vicon), "--no-plots"])
    assert result.exit_code == 0, result.output
    assert "MSE x" in result.output and "Position RMSE" in result.output
    result = runner.invoke(evaluate, [str(out), "--truth", str(vicon), "--marker", "LFIN", "--json", "--no-plots"])
    assert result.exit_code == 1 and "metrics.json exists (written by `evaluate`" in result.output  # issue 16
    result = runner.invoke(evaluate, [str(out), "--truth", str(vicon), "--marker", "LFIN", "--json", "--no-plots",
                                      "--force"])
    assert result.exit_code == 0, result.output
    assert list(json.loads(result.stdout)["hands"]) == ["left"]
    result = runner.invoke(evaluate, [str(out), "--truth", str(tmp_path / "missing.csv")])
    assert result.exit_code == 1 and "missing.csv" in result.output and "Traceback" not in result.output
    result = runner.invoke(evaluate, [str(out), "--truth", str(vicon), "--marker", "HEAD", "--hand", "right"])
    assert result.exit_code == 1 and "HEAD" in result.output


def test_output_without_trajectories_is_a_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    result = CliRunner().invoke(evaluate, [str(tmp_path / "empty"), "--truth", str(tmp_path / "x.csv")])
    assert result.exit_code == 1 and "trajectory_left.csv" in result.output


def test_convention_offset_sign(tmp_path):
    """``t_truth = t_ours + offset``: a Vicon recording that starts 2 s before ours gives +2 s."""
    out, vicon = make_case(tmp_path, truth(offset=2.0), hands=("right",))
    assert evaluate_output(out, vicon, plots_dir=False, write=False)["clock"]["offset_s"] == pytest.approx(2.0, abs=2e-3)


def test_thesis_table_layout_and_config_errors(tmp_path):
    from handtraj.tensorpipe.evaluate.evaluation import format_thesis_table

    out, vicon = make_case(tmp_path, truth(), hands=("left", "right"), noise_m=0.002)
    report = evaluate_output(out, vicon, plots_dir=False, write=False)
    table = format_thesis_table({"PM 2H": report})
    assert table.splitlines()[0] == "| Trajectory | PM 2H lhand | PM 2H rhand |"
    normalised = report["hands"]["left"]["thesis"]["normalised_mse"]
    assert f"{normalised / 1e-3:.2f}" in table.splitlines()[4]
    bad = tmp_path / "bad.yaml"
    bad.write_text("clock:\n  rate_hz: -1\n")
    result = CliRunner().invoke(evaluate, [str(out), "--truth", str(vicon), "--config", str(bad)])
    assert result.exit_code == 1 and "rate_hz" in result.output and "Traceback" not in result.output


def test_unreliable_clock_is_reported_not_hidden(tmp_path):
    """Our trajectory as 25 % valid fragments with 3 cm noise: whatever lag the speeds give, the
    report must say it is not to be trusted; the registration of the 3D positions still finds it."""
    from handtraj.tensorpipe.evaluate.config import load_evaluate_config

    valid = np.ones(210, bool)
    for start in range(0, 210, 20):
        valid[start + 5:start + 20] = False
    out, vicon = make_case(tmp_path, truth(), hands=("right",), noise_m=0.03, invalid_rows=np.flatnonzero(~valid))
    speed = evaluate_output(out, vicon, plots_dir=False, write=False,
                            config=load_evaluate_config(overrides={"clock": {"method": "speed"}}))
    assert any("clock offset" in w for w in speed["warnings"])
    report = evaluate_output(out, vicon, plots_dir=False, write=False)
    assert report["clock"]["method"].startswith("rigid registration over candidate offsets")
    assert report["clock"]["offset_s"] == pytest.approx(1.737, abs=0.02)
    assert report["clock"]["margin"] > 0.1


@pytest.mark.parametrize("offset", [1.737, 0.6071])
def test_clock_offset_with_the_marker_on_the_back_of_the_hand(tmp_path, offset):
    """The position markers sit 2.3 cm from the point we track (fixed on the hand); the Nexus
    segments give the hand's orientation, so the lever is estimated with the registration and the
    offset (no multiple of the 1/60 s candidate spacing) is found to a few milliseconds."""
    from handtraj.tensorpipe.evaluate.config import load_evaluate_config

    out, vicon = make_case(tmp_path, truth(offset=offset), marker_lever_m=(0.0, 0.012, 0.02), noise_m=0.001)
    report = evaluate_output(out, vicon, plots_dir=False, write=False)
    assert report["clock"]["method"].endswith("marker lever on the hand")
    assert report["clock"]["offset_s"] == pytest.approx(offset, abs=2e-3)
    plain = evaluate_output(out, vicon, plots_dir=False, write=False,
                            config=load_evaluate_config(overrides={"clock": {"lever": False}}))
    # without the lever the rigid fit trades the marker's turn against the clock (~5 ms here; this
    # motion is fast, slow traction loses hundreds: tests/evaluate/test_align.py)
    assert abs(plain["clock"]["offset_s"] - offset) > 3e-3


def test_clock_confidence_reports_the_runner_up_and_the_cost_curve(tmp_path):
    out, vicon = make_case(tmp_path, truth(), hands=("right",), noise_m=0.002)
    report = evaluate_output(out, vicon, plots_dir=False, write=False)
    clock = report["clock"]
    assert clock["confidence"] == "clear"
    assert not any("clock offset" in w for w in report["warnings"])
    assert clock["second_best_offset_s"] is not None and abs(clock["second_best_offset_s"] - clock["offset_s"]) >= 0.5
    assert clock["second_to_best_ratio"] > 1.0
    curve = clock["cost_curve"]
    assert curve["offsets_from_s"] < clock["offset_s"] < curve["offsets_to_s"]
    assert curve["best_unexplained_fraction"] <= curve["median_unexplained_fraction"] <= curve["worst_unexplained_fraction"]
    assert 2 <= len(curve["sampled_offsets_s"]) == len(curve["sampled_unexplained_fraction"]) <= 61
    json.dumps(clock)  # metrics.json takes it as it is


def test_clock_offset_of_an_unrelated_trajectory_is_flagged_in_one_line(tmp_path):
    """Noise far larger than the movement: no offset fits clearly better than the others."""
    out, vicon = make_case(tmp_path, truth(), hands=("right",), noise_m=0.4)
    report = evaluate_output(out, vicon, plots_dir=False, write=False)
    assert report["clock"]["confidence"] == "ambiguous"
    lines = [w for w in report["warnings"] if w.startswith("clock offset")]
    assert len(lines) == 1 and "ambiguous" in lines[0] and "\n" not in lines[0]
def test_empty_truth_file_is_named_empty(tmp_path):
    from handtraj.tensorpipe.evaluate.config import EvaluateConfig
    from handtraj.tensorpipe.evaluate.truth import load_truth

    empty = tmp_path / "truth.csv"
    empty.write_text("\n\n")
    with pytest.raises(ValueError, match=r"truth\.csv: the ground-truth file is empty"):
        load_truth(empty, EvaluateConfig(), ["left", "right"])


def test_plots_never_replace_a_users_file(tmp_path):
    out, vicon = make_case(tmp_path, truth(), hands=("left",))
    plots = tmp_path / "D"
    plots.mkdir()
    (plots / "positions_left.png").write_bytes(b"my figure")
    result = CliRunner().invoke(evaluate, [str(out), "--truth", str(vicon), "--plots", str(plots), "--force"])
    assert result.exit_code == 1 and "positions_left.png exists and was not written by tensorpipe" in result.output
    assert (plots / "positions_left.png").read_bytes() == b"my figure"
    assert not (out / "evaluation" / "metrics.json").exists()  # nothing half-written either
    (plots / "positions_left.png").unlink()
    assert CliRunner().invoke(evaluate, [str(out), "--truth", str(vicon), "--plots", str(plots)]).exit_code == 0
    assert (plots / "positions_left.png").read_bytes().startswith(b"\x89PNG")


def test_svd_failure_names_the_files(tmp_path, monkeypatch):
    out, vicon = make_case(tmp_path, truth(), hands=("left",))

    def no_convergence(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(np.linalg, "svd", no_convergence)
    result = CliRunner().invoke(evaluate, [str(out), "--truth", str(vicon), "--no-plots"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "SVD did not converge" in result.output and str(vicon) in result.output and str(out) in result.output
