"""``jaxskel bench``: stage names are checked before any work; the table's rows."""

import numpy as np
import pytest

from jaxskel import bench, cli


def test_unknown_stage_is_one_line_naming_it_and_the_valid_ones(capsys, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("a stage ran")

    monkeypatch.setattr(bench, "_module", no_work)
    code = cli.main(["bench", "--stages", "render", "bogus"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("jaxskel: error: ")
    assert "'bogus'" in err and "valid: render, carve, scoop, match, fit, pipeline" in err
    assert "'render'" not in err


def test_stages_run_in_the_table_s_order():
    assert bench.check_stages(["fit", "carve"]) == ["carve", "fit"]
    assert bench.check_stages(None) == list(bench.STAGES)


def test_table_puts_the_paper_s_figure_beside_ours():
    table = bench.format_table(
        {
            "device": "cpu",
            "cpus": [0, 1],
            "stages": {
                "carve": {"jaxskel_ms": 5.0, "numpy_ms": 60.0, "frames": 8},
                "fit": {"jaxskel_ms": 0.5, "scipy_lm": {"ms": 4.0, "xtol": 0.03}},
            },
        }
    )
    lines = table.splitlines()
    assert lines[0] == "device: cpu, 2 CPUs"
    assert any(line.split()[:3] == ["carve", "jaxskel_ms", "5.000"] and line.endswith("10.0 ms") for line in lines)
    assert any(line.split()[:3] == ["carve", "numpy_ms", "60.000"] for line in lines)
    assert any(line.split()[:3] == ["fit", "scipy_lm.ms", "4.000"] for line in lines)
    assert not any("frames" in line or "xtol" in line for line in lines)


@pytest.mark.slow
def test_match_stage_times_every_part_and_its_dtw_agrees_with_numpy():
    from jaxskel.bench import match as bench_match

    result = bench_match.run(quick=True, source="synthetic")
    for key in ("jaxskel_ms", "paper_options_ms", "stage_geodesics_and_C_us", "stage_sides_and_interior_us"):
        assert np.isfinite(result[key]) and result[key] > 0, key
    assert result["dtw_results_agree"]
