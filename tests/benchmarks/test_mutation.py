"""The mutation report's bookkeeping (benchmarks/mutation.py): its score and what it calls
accounted for, on a hand-made set of mutant statuses."""

from __future__ import annotations

import pytest

from benchmarks.mutation import EQUIVALENT_DIR, module_of, read_equivalents, summarise


def test_module_of_functions_and_methods():
    assert module_of("vilma_opt.refine.observe.x_floor__mutmut_3") == "vilma_opt.refine.observe"
    assert module_of("vilma_opt.estimate.xǁThetaEstimateǁdiagnostics__mutmut_5") == "vilma_opt.estimate"


def test_score_counts_timeouts_as_caught_and_argued_survivors_out():
    status = {
        "m.a.x_f__mutmut_1": "killed",
        "m.a.x_f__mutmut_2": "timeout",
        "m.a.x_f__mutmut_3": "survived",
        "m.a.x_f__mutmut_4": "survived",
        "m.a.x_f__mutmut_5": "no tests",
        "m.b.x_g__mutmut_1": "killed",
        "m.b.x_g__mutmut_2": "not checked",
    }
    equivalent = {"m.a.x_f__mutmut_3": "same result", "m.a.x_f__mutmut_1": "was argued, now killed"}
    s = summarise(status, equivalent)
    a = s["modules"]["m.a"]
    assert (a["mutants"], a["killed"], a["timeout"], a["survived"], a["no_tests"], a["argued"]) == (
        5, 1, 1, 2, 1, 1,
    )
    assert a["score"] == pytest.approx(2 / 4)  # caught 2 of the 4 not argued
    assert s["modules"]["m.b"]["score"] == pytest.approx(1 / 2)  # a mutant not run counts against
    assert s["modules"]["m.b"]["not_run"] == 1
    assert s["total"]["score"] == pytest.approx(3 / 6)
    assert s["unexplained"] == ["m.a.x_f__mutmut_4", "m.a.x_f__mutmut_5"]
    assert s["stale"] == ["m.a.x_f__mutmut_1"]  # an argument for a mutant that is now killed


def test_equivalents_file_format(tmp_path):
    (tmp_path / "a.txt").write_text("# comment\n\nm.x_f__mutmut_1: chunk size\n", encoding="utf-8")
    assert read_equivalents(tmp_path) == {"m.x_f__mutmut_1": "chunk size"}
    (tmp_path / "b.txt").write_text("m.x_f__mutmut_2 has no reason\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"b.txt:1: expected 'MUTANT: reason'"):
        read_equivalents(tmp_path)
    (tmp_path / "b.txt").write_text("m.x_f__mutmut_1: again\n", encoding="utf-8")
    with pytest.raises(ValueError, match="argued twice"):
        read_equivalents(tmp_path)


def test_the_shipped_arguments_parse():
    """Every line of benchmarks/mutation_equivalent/ names a mutant of a core module and gives a
    reason."""
    for name, reason in read_equivalents(EQUIVALENT_DIR).items():
        assert name.startswith("vilma_opt.") and "__mutmut_" in name, name
        assert len(reason) >= 10, (name, reason)


def test_every_mutant_falls_in_exactly_one_suite():
    """The suites split the core's modules: a survivor re-run by name goes to one suite."""
    from benchmarks.mutation import SUITES, in_suite

    for name in (
        "vilma_opt.estimate.x_estimate_source__mutmut_1",
        "vilma_opt.reconstruct.x_sensor_to_world__mutmut_3",
        "vilma_opt.filtering.outliers.x_f__mutmut_1",
        "vilma_opt.refine.observe.x_observe_floor__mutmut_2",
        "vilma_opt.refine.api.xǁRefineResultǁx__mutmut_2",
        "vilma_opt.slope.kinematics.x_pose__mutmut_9",
    ):
        assert sum(in_suite(name, s) for s in SUITES) == 1, name
