"""Typed configuration: defaults and presets load, bad keys and values are refused with the dotted
path of the key (and the file, for user files)."""

from __future__ import annotations

import pytest

from handtraj.tensorpipe.config import (
    ConfigError,
    HandConfig,
    ProcessingConfig,
    bundled_config,
    bundled_preset_names,
    from_mapping,
    load_processing_config,
    to_mapping,
)


#: tensorpipe/config.py: validation in a dataclass' __post_init__ raises ConfigError via _require,
#: which from_mapping re-raises without the dotted path (it only prefixes plain ValueError/TypeError).
#: Reported to the coordinator; the tests stay strict so they turn green (XPASS -> fail) with the fix.


def test_defaults_load_and_match_the_dataclass_defaults():
    config = load_processing_config()
    assert isinstance(config, ProcessingConfig)
    assert config.lifting.method == "fit" and config.itp.sweep_step_m == 0.005
    assert config.fit == ProcessingConfig().fit
    assert config.depth == ProcessingConfig().depth  # YAML and dataclass defaults agree
    assert config.itp == ProcessingConfig().itp
    assert config.trajectory.position_keypoint == 5  # thesis


@pytest.mark.parametrize("preset", bundled_preset_names())
def test_every_bundled_preset_loads(preset):
    config = load_processing_config(preset=preset)
    assert isinstance(config, ProcessingConfig)


def test_thesis_grasp_preset_is_the_thesis():
    config = load_processing_config(preset="thesis_grasp")
    assert config.lifting.method == "itp-sweep" and config.filter.zero_phase is False
    for finger, limits in config.hand.joint_limits_deg.items():
        assert limits == [[0, 90], [-10, 10], [-10, 10]], finger  # thesis eq. 4.9
    # a preset only overrides: the bone lengths stay the defaults
    assert config.hand.bone_lengths_m == load_processing_config().hand.bone_lengths_m


def test_round_trip_through_plain_mappings():
    config = load_processing_config(preset="thesis_grasp")
    assert from_mapping(ProcessingConfig, to_mapping(config)) == config


@pytest.mark.parametrize(
    "overrides, path, words",
    [
        ({"itp": {"modee": "exact"}}, "config.itp", ["unknown key", "modee"]),
        ({"depht": {}}, "config", ["unknown key", "depht"]),
        pytest.param({"lifting": {"method": "magic"}}, "config.lifting", ["fit, itp, itp-sweep, naive"]),
        pytest.param({"fit": {"depth_sigma_m": -1}}, "config.fit", ["positive"]),
        ({"fit": {"solver": "adam"}}, "config.fit", ["lbfgs or batched"]),
        ({"itp": {"sweep_step_m": "5mm"}}, "config.itp.sweep_step_m", ["expected a number"]),
        pytest.param({"depth": {"window_px": 4}}, "config.depth", ["odd"]),
        ({"depth": {"window_px": 7.0}}, "config.depth.window_px", ["integer"]),
        pytest.param({"depth": {"min_m": 5.0}}, "config.depth", ["min_m < max_m"]),
        pytest.param({"hand": {"bone_lengths_m": {"index": [95, 40, 24, 21]}}}, "config.hand", ["metres"]),
        pytest.param({"hand": {"bone_lengths_m": {"index": [0.09, 0.04]}}}, "config.hand", ["index", "4 lengths"]),
        pytest.param({"hand": {"bone_lengths_m": {"pinky": [0.09, 0.04, 0.02, 0.02]}}}, "config.hand", ["unknown finger"]),
        pytest.param({"hand": {"joint_limits_deg": {"index": [[10, 0], [0, 1], [0, 1]]}}}, "config.hand", ["index"]),
        ({"filter": {"enabled": "yes"}}, "config.filter.enabled", ["true/false"]),
        ({"trajectory": {"orientation_keypoints": [0, 9]}}, "config.trajectory.orientation_keypoints", ["3 values"]),
    ],
)
def test_bad_settings_are_refused_with_their_dotted_path(overrides, path, words):
    with pytest.raises(ConfigError) as error:
        load_processing_config(overrides=overrides)
    message = str(error.value)
    assert message.startswith(path + ":") or message.startswith(path + "."), message
    for word in words:
        assert word in message, message


def test_user_file_validation_errors_name_the_file_and_key(tmp_path):
    user = tmp_path / "mine.yaml"
    user.write_text("itp:\n  angle_margin_deg: 90\n")
    with pytest.raises(ConfigError, match=r"mine\.yaml\.itp: angle_margin_deg"):
        load_processing_config(path=user)


def test_user_file_errors_name_the_file(tmp_path):
    user = tmp_path / "mine.yaml"
    user.write_text("itp:\n  sweep_step_m: fine\n")
    with pytest.raises(ConfigError, match=r"mine\.yaml\.itp\.sweep_step_m: expected a number"):
        load_processing_config(path=user)
    user.write_text("itp: [unclosed\n")
    with pytest.raises(ConfigError, match=r"mine\.yaml: not valid YAML"):
        load_processing_config(path=user)
    with pytest.raises(ConfigError, match="does not exist"):
        load_processing_config(path=tmp_path / "nope.yaml")


def test_user_file_overrides_defaults(tmp_path):
    user = tmp_path / "mine.yaml"
    user.write_text("lifting:\n  method: naive\ndepth:\n  window_px: 9\n")
    config = load_processing_config(path=user, overrides={"itp": {"min_confidence": 0.3}})
    assert (config.lifting.method, config.depth.window_px, config.itp.min_confidence) == ("naive", 9, 0.3)
    assert config.itp.sweep_step_m == 0.005  # untouched keys keep the defaults


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(ConfigError, match="thesis_grasp"):
        load_processing_config(preset="nope")


def test_hand_config_needs_every_finger():
    hand = dict(bundled_config("default.yaml")["hand"])
    hand["bone_lengths_m"] = {k: v for k, v in hand["bone_lengths_m"].items() if k != "thumb"}
    with pytest.raises(ConfigError, match="thumb"):
        from_mapping(HandConfig, hand, "hand")
