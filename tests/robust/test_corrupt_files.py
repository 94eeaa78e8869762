"""Truncated and bit-flipped files of every format, through the library readers and the CLI.

Every damaged file must end in an InputFileError naming it (one ``vilma-opt: error:`` line and
exit code 2 on the command line, with no output left behind), or in a correct result: the
original data when a checksum covers every byte or only bytes that carry nothing were cut, a
prefix of the rows for the text formats, a valid object for the formats without checksums.
"""

from __future__ import annotations

import numpy as np
import pytest

from vilma_opt.config import OutputConfig
from vilma_opt.errors import InputFileError
from vilma_opt.model import Capture

from .conftest import assert_no_file, assert_nothing_published, assert_one_line_error, invoke
from .corpus import (
    CAPTURE_FORMATS,
    CHECKSUMMED,
    CLOUD_FORMATS,
    FORMATS,
    check_result,
    copy_sample,
    mutate_sample,
    read_format,
    same_value,
)

CUTS = ("empty", "header-10", "header-100", "mid-data", "last-byte")
FLIP_SEEDS = range(6)


def _cut_at(name: str, size: int) -> int:
    return {
        "empty": 0,
        "header-10": 10,
        "header-100": 100,
        "mid-data": size // 2,
        "last-byte": size - 1,
    }[name]


def _rows(value) -> np.ndarray:
    if hasattr(value, "theta_rad"):
        return np.column_stack([value.t_s, value.theta_rad])
    return np.column_stack([value.t_s, value.positions_xyz, value.quat_xyzw])


def _truncated(samples, fmt, cut, tmp_path):
    sample = samples[fmt]
    path = copy_sample(sample, tmp_path / "in")
    victim = tmp_path / "in" / sample.mutable[0]
    data = victim.read_bytes()
    victim.write_bytes(data[: _cut_at(cut, len(data))])
    return sample, path


def _assert_truncated_read(sample, path):
    """InputFileError naming the file, or what the file still holds, exactly."""
    try:
        value = read_format(sample.fmt, path)
    except InputFileError as exc:
        assert str(path) in str(exc)
        assert "\n" not in str(exc).strip()
        return "error"
    if sample.fmt in ("tum", "theta"):  # whole lines survive; the cut one may lose digits
        got, want = _rows(value), _rows(sample.value)
        assert got.shape[0] <= want.shape[0]
        np.testing.assert_array_equal(got[:-1], want[: got.shape[0] - 1])
        np.testing.assert_allclose(got[-1, 0], want[got.shape[0] - 1, 0], rtol=0, atol=1.0)
    else:  # a binary file may only lose bytes that carry nothing (sqlite's last page slack)
        assert same_value(value, sample.value), f"{path} read as different data"
    return "read"


@pytest.mark.parametrize("cut", CUTS)
@pytest.mark.parametrize("fmt", FORMATS)
def test_truncated_file_library(samples, fmt, cut, tmp_path):
    sample, path = _truncated(samples, fmt, cut, tmp_path)
    outcome = _assert_truncated_read(sample, path)
    if cut in ("empty", "header-10", "header-100") or fmt in CHECKSUMMED + (
        "las",
        "laz",
        "npz",
        "ply",
        "pcd",
    ):
        assert outcome == "error"


@pytest.mark.parametrize("seed", FLIP_SEEDS)
@pytest.mark.parametrize("fmt", FORMATS)
def test_bit_flipped_file_library(samples, fmt, seed, tmp_path):
    sample = samples[fmt]
    path, what = mutate_sample(
        sample, tmp_path / "in", np.random.default_rng([seed, 7]), mutation="flip"
    )
    try:
        value = read_format(fmt, path)
    except InputFileError as exc:
        assert str(path) in str(exc), what
        return
    size = sum(p.stat().st_size for p in (tmp_path / "in").rglob("*") if p.is_file())
    # A format without checksums may read flipped values: they must still make a valid object.
    assert check_result(sample, value, size, exact=fmt in CHECKSUMMED) is None, what
    if fmt in CHECKSUMMED + ("npz",):
        pytest.fail(f"{what}: a checksummed file read without error")


def test_ros2_metadata_truncated(samples, tmp_path):
    for fmt in ("db3", "mcap"):
        sample = samples[fmt]
        path = copy_sample(sample, tmp_path / fmt)
        meta = tmp_path / fmt / sample.mutable[1]
        meta.write_bytes(meta.read_bytes()[:40])
        with pytest.raises(InputFileError) as excinfo:
            read_format(fmt, path)
        assert str(path) in str(excinfo.value)


# ------------------------------------------------------------------------------- the CLI


@pytest.mark.parametrize("fmt", CAPTURE_FORMATS + CLOUD_FORMATS)  # what ``info`` reads
@pytest.mark.parametrize("cut", ["header-100", "mid-data"])
def test_truncated_file_info(samples, fmt, cut, tmp_path):
    _, path = _truncated(samples, fmt, cut, tmp_path)
    assert_one_line_error(invoke("info", path), path)


@pytest.mark.parametrize("fmt", CAPTURE_FORMATS + CLOUD_FORMATS)
def test_truncated_file_convert_writes_nothing(samples, fmt, tmp_path):
    _, path = _truncated(samples, fmt, "mid-data", tmp_path)
    target = tmp_path / "out" / ("converted.npz" if fmt in CAPTURE_FORMATS else "converted.ply")
    target.parent.mkdir()
    assert_one_line_error(invoke("convert", path, target), path)
    assert_no_file(target)


def _assert_same_data(converted, held):
    """``converted`` holds ``held``'s data. A capture in .npz keeps every float64 exactly; a
    cloud in LAS keeps its points to half the default coordinate step (``output.las_scale_m``)
    and its times to 1 us (a double of adjusted GPS time near 1e9 s rounds to ~1e-7 s)."""
    assert type(converted) is type(held)
    if isinstance(held, Capture):
        assert same_value(converted, held)
        return
    step_m = OutputConfig().las_scale_m
    np.testing.assert_allclose(converted.points_xyz, held.points_xyz, rtol=0, atol=step_m / 2)
    np.testing.assert_allclose(converted.t_s, held.t_s, rtol=0, atol=1e-6)
    for name in ("intensity", "profile_index", "beam_index"):
        np.testing.assert_array_equal(getattr(converted, name), getattr(held, name), err_msg=name)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("fmt", ["e57", "e57-cloud", "npz", "laz", "bag", "mcap"])
def test_flipped_file_convert(samples, fmt, seed, tmp_path):
    """A flipped file either converts to what it holds or fails without writing anything."""
    sample = samples[fmt]
    path, what = mutate_sample(
        sample, tmp_path / "in", np.random.default_rng([seed, 11]), mutation="flip"
    )
    target = tmp_path / "out" / ("converted.npz" if sample.kind == "capture" else "converted.las")
    target.parent.mkdir()
    result = invoke("convert", path, target)
    if result.exit_code == 0:
        assert fmt not in CHECKSUMMED + ("npz",), what
        held = read_format(fmt, path)
        converted = read_format("npz" if sample.kind == "capture" else "las", target)
        _assert_same_data(converted, held)
    else:
        assert_one_line_error(result, path)
        assert_no_file(target)


@pytest.mark.parametrize("cut", ["header-10", "mid-data"])
def test_truncated_theta_in_compare_and_reconstruct(samples, cut, tmp_path):
    _, bad = _truncated(samples, "theta", cut, tmp_path)
    good = samples["theta"].root
    out = tmp_path / "cmp"
    if cut == "mid-data":  # still a valid, shorter series: a correct comparison
        result = invoke("compare", "--theta", bad, good, "--out", out)
        assert result.exit_code == 0, result.output
        assert (out / "metrics.json").exists()
        return
    assert_one_line_error(invoke("compare", "--theta", bad, good, "--out", out), bad)
    assert_nothing_published(out)
    out = tmp_path / "rec"
    assert_one_line_error(
        invoke("reconstruct", samples["npz"].root, "--theta", bad, "--out", out), bad
    )
    assert_nothing_published(out)


def test_truncated_trajectory_in_compare(samples, tmp_path):
    _, bad = _truncated(samples, "tum", "header-100", tmp_path)
    out = tmp_path / "cmp"
    result = invoke("compare", "--trajectory", bad, samples["tum"].root, "--out", out)
    assert_one_line_error(result, bad)
    assert_nothing_published(out)


def test_truncated_clouds_in_compare(samples, tmp_path):
    _, bad = _truncated(samples, "laz", "mid-data", tmp_path)
    out = tmp_path / "cmp"
    result = invoke("compare", bad, "--reference", samples["ply"].root, "--out", out)
    assert_one_line_error(result, bad)
    assert_nothing_published(out)


def test_corrupt_capture_in_refine_publishes_nothing(samples, tmp_path):
    for fmt in CAPTURE_FORMATS:
        _, bad = _truncated(samples, fmt, "mid-data", tmp_path / fmt)
        out = tmp_path / fmt / "out"
        assert_one_line_error(invoke("refine", bad, "--out", out), bad)
        assert_nothing_published(out)


def test_verbose_shows_the_traceback(samples, tmp_path):
    """-v is the way to the traceback; without it there is none (checked everywhere above)."""
    _, bad = _truncated(samples, "npz", "mid-data", tmp_path)
    result = invoke("info", bad, "-v")
    assert result.exit_code != 0
    assert isinstance(result.exception, InputFileError)
