"""Configurations that must be refused: wrong units, unknown keys, impossible geometry, bad TOML,
bad ``--set`` values. Each ends in one error line naming the config file (when there is one) and
the key, and a run given one publishes nothing."""

from __future__ import annotations

import pytest

from vilma_opt.config import load_config
from vilma_opt.errors import ConfigError

from .conftest import assert_nothing_published, assert_one_line_error, invoke

CONFIG_FILES = {
    "wheel-in-mm": (
        "[device]\ndistance_per_turn_m = 1572\n",
        ("device.distance_per_turn_m", "millimetres"),
    ),
    "r1-in-mm": (
        "[device]\nptf_floor_distance_m = 130\n",
        ("device.ptf_floor_distance_m", "millimetres"),
    ),
    "r2-in-cm": (
        "[device]\nupright_down_channel_distance_m = 42.0\n",
        ("device.upright_down_channel_distance_m", "centimetres"),
    ),
    "fov-in-radians": (
        "[device]\nfield_of_view_deg = 5.236\n",
        ("device.field_of_view_deg", "radians"),
    ),
    "channel-in-radians": (
        "[device]\nup_channel_width_deg = 0.3927\n",
        ("device.up_channel_width_deg", "radians"),
    ),
    "unknown-key": (
        "[device]\nrolling_radius_m = 0.25\n",
        ("device.rolling_radius_m", "unknown key"),
    ),
    "unknown-section": ("[wheel]\nradius_m = 0.25\n", ("wheel", "unknown key")),
    "r1-beyond-r0": (
        "[device]\nptf_floor_distance_m = 0.3\n",
        ("device", "R1 = 0.3 m", "must be smaller than the rolling radius"),
    ),
    "ranges-crossed": ("[device]\nmin_range_m = 200.0\n", ("device", "min_range_m < max_range_m")),
    "channel-beyond-fov": (
        "[device]\ndown_channel_width_deg = 170.0\n",
        ("device", "down_channel_width_deg"),
    ),
    "text-for-number": ('[device]\nprofile_rate_hz = "fast"\n', ("device.profile_rate_hz",)),
    "infinite": ("[refine]\njerk_scale_rad_s3 = inf\n", ("refine.jerk_scale_rad_s3", "finite")),
    "nan": ("[device]\nmax_range_m = nan\n", ("device.max_range_m", "finite")),
    "scalar-for-section": ("device = 3\n", ("device",)),
    "bad-toml": ("[device\ndistance_per_turn_m = 1.572\n", ("not valid TOML",)),
    "duplicate-key": ("[device]\nmin_range_m = 0.1\nmin_range_m = 0.2\n", ("not valid TOML",)),
}

SET_VALUES = {
    "device.profile_rate_hz=fast": ("device.profile_rate_hz",),
    "noequals": ("--set 'noequals'", "section.key=value"),
    "=3": ("--set '=3'", "section.key=value"),
    "device=3": ("device",),
    "device.nosuch=1": ("device.nosuch", "unknown key"),
    "device.beams_per_profile=1.5": ("device.beams_per_profile",),
    "refine.jerk_scale_rad_s3=inf": ("refine.jerk_scale_rad_s3", "finite"),
    "device.field_of_view_deg=nan": ("device.field_of_view_deg", "finite"),
    "device.distance_per_turn_m=1572": ("device.distance_per_turn_m", "millimetres"),
    "input.laser_to_sensor_rotation=[[2,0,0],[0,1,0],[0,0,1]]": ("laser_to_sensor_rotation",),
    "output.cloud_formats=['xyz']": ("output.cloud_formats",),
    "device.min_range_m=-1": ("device", "min_range_m"),
    "device.profile_rate_hz.x=1": ("device.profile_rate_hz",),
}


@pytest.mark.parametrize("name", sorted(CONFIG_FILES))
def test_bad_config_file(samples, tmp_path, name):
    text, phrases = CONFIG_FILES[name]
    cfg = tmp_path / f"{name}.toml"
    cfg.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as excinfo:
        load_config(cfg)
    for phrase in (str(cfg), *phrases):
        assert phrase in str(excinfo.value)
    assert_one_line_error(invoke("info", samples["npz"].root, "--config", cfg), cfg, *phrases)


@pytest.mark.parametrize("override", sorted(SET_VALUES))
def test_bad_set_value(samples, override):
    with pytest.raises(ConfigError):
        load_config(None, [override])
    assert_one_line_error(
        invoke("info", samples["npz"].root, "--set", override), *SET_VALUES[override]
    )


def test_config_not_utf8_missing_or_a_folder(samples, tmp_path):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe[device]\n")
    assert_one_line_error(
        invoke("info", samples["npz"].root, "--config", binary), binary, "not valid TOML"
    )
    missing = tmp_path / "missing.toml"
    assert_one_line_error(
        invoke("info", samples["npz"].root, "--config", missing), missing, "not found"
    )
    assert_one_line_error(
        invoke("info", samples["npz"].root, "--config", tmp_path), tmp_path, "cannot read"
    )


@pytest.mark.parametrize("command", ["refine", "estimate", "reconstruct"])
def test_bad_config_publishes_nothing(samples, tmp_path, command):
    cfg = tmp_path / "mm.toml"
    cfg.write_text(CONFIG_FILES["wheel-in-mm"][0], encoding="utf-8")
    out = tmp_path / "out"
    extra = ["--theta", samples["theta"].root] if command == "reconstruct" else []
    result = invoke(command, samples["npz"].root, *extra, "--out", out, "--config", cfg)
    assert_one_line_error(result, cfg, "device.distance_per_turn_m")
    assert_nothing_published(out)
    result = invoke(
        command, samples["npz"].root, *extra, "--out", out, "--set", "refine.max_iterations=many"
    )
    assert_one_line_error(result, "refine.max_iterations")
    assert_nothing_published(out)
