"""jaxskel.report: Markdown results tables from run folders (fake runs written in tmp_path)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from jaxskel import evaluate, report, skeleton
from jaxskel.errors import InputError

TABLE1 = ("01_01", "02_01", "02_05", "03_01", "05_02", "13_17", "13_18", "13_29", "16_11")


def _block(frames: int, limb_errors: dict, median: float = 30.0, within=(0.75, 0.96), all_within=(0.04, 0.70)) -> dict:
    """A metrics.json block of evaluate.summarize's shape with chosen numbers."""
    return {
        "frames": frames,
        "evaluated": frames,
        "failed": 0,
        "status_counts": {"ok": frames},
        "grid_counts": {"96x96x128": frames},
        "limb_errors": dict(limb_errors),
        "limb_error_rate": {j: limb_errors[j] / frames for j in report.LIMBS},
        "joint_error_mm": {
            j: {"median": median + k, "p25": median - 10 + k, "p75": median + 10 + k, "p95": median + 50 + k}
            for k, j in enumerate(report.JOINTS)
        },
        "joints_within": {"50": within[0], "100": within[1]},
        "all_joints_within": {"50": all_within[0], "100": all_within[1]},
    }


def _write_run(folder: Path, config: dict, sequences: dict, total: dict, timing=None) -> Path:
    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    (folder / "metrics.json").write_text(
        json.dumps({"sequences": sequences, "total": total, "timing_ms": timing or {}})
    )
    return folder


def _config(name="table1", cmu_dir="/data/cmu", sequences=TABLE1, step=20, method=None) -> dict:
    config = {
        "name": name,
        "experiment": "evaluate",
        "data": {
            "source": "cmu",
            "cmu_dir": cmu_dir,
            "sequences": list(sequences),
            "frame_step": step,
            "max_frames": None,
        },
        "rig": {"n_cameras": 10},
        "grid": {"shape": [96, 96, 128], "voxel_size": 0.015, "fallback_shape": [128, 128, 144]},
    }
    if method is not None:
        config["method"] = method
    return config


@pytest.fixture
def configs_dir(tmp_path) -> Path:
    folder = tmp_path / "configs"
    folder.mkdir()
    (folder / "table1.yaml").write_text(
        "name: table1\nexperiment: evaluate\ndata:\n  source: cmu\n  cmu_dir: null\n"
        "  sequences: [01_01, 02_01, 02_05, 03_01, 05_02, 13_17, 13_18, 13_29, 16_11]\n  frame_step: 1\n"
        "rig:\n  n_cameras: 10\ngrid:\n  fallback_shape: [128, 128, 144]\n"
    )
    (folder / "cmu_dev.yaml").write_text(
        "extends: table1.yaml\nname: cmu_dev\ndata:\n  cmu_dir: null\n  sequences: [61_05, 05_10]\n"
    )
    return folder


@pytest.fixture
def test_run(tmp_path) -> Path:
    # 13_29: 230 frames, 9 right hands wrong (3.9 %); 01_01: 138 frames, 1 (0.7 %); total 368 frames.
    seqs = {
        "13_29": _block(230, {"FootR": 2, "FootL": 6, "HandR": 9, "HandL": 6}),
        "01_01": _block(138, {"FootR": 0, "FootL": 0, "HandR": 1, "HandL": 1}),
    }
    total = _block(368, {"FootR": 2, "FootL": 6, "HandR": 10, "HandL": 7}, median=41.0)
    return _write_run(
        tmp_path / "runs" / "test",
        _config(sequences=("01_01", "13_29")),
        seqs,
        total,
        timing={"carve": 7.9, "scoop": 4.9, "match": 0.94, "fit": 2.6, "total": 16.4},
    )


@pytest.fixture
def dev_run(tmp_path) -> Path:
    seqs = {"61_05": _block(100, {"FootR": 1, "FootL": 2, "HandR": 13, "HandL": 4})}
    total = _block(100, {"FootR": 1, "FootL": 2, "HandR": 13, "HandL": 4}, median=55.0, within=(0.61, 0.93))
    return _write_run(
        tmp_path / "runs" / "dev",
        _config(name="cmu_dev", cmu_dir="/data/cmu-dev", sequences=("61_05",), step=10, method="paper"),
        seqs,
        total,
    )


def _rows(markdown: str) -> dict[str, list[str]]:
    """Table rows by their first cell."""
    rows = {}
    for line in markdown.splitlines():
        if line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            rows.setdefault(cells[0], cells[1:])
    return rows


def _header(markdown: str, first: str) -> list[str]:
    for line in markdown.splitlines():
        if line.startswith(f"| {first} |"):
            return [c.strip() for c in line.strip().strip("|").split("|")]
    raise AssertionError(f"no table headed {first!r}")


def test_table1_numbers_in_their_rows_and_the_paper_over_the_same_sequences(test_run, configs_dir):
    run = report.load_run(test_run, configs_dir)
    assert run.split == "test" and run.method == "default"
    md = report.table1_summary([run])
    assert _header(md, "Table 1") == ["Table 1", "test, default", "paper"]
    rows = _rows(md)
    assert rows["frames"] == ["368", str(2750 + 4591)]
    assert rows["HandR farther than 100 mm"][0] == "2.7 %"  # 10 / 368
    assert rows["HandL farther than 100 mm"][0] == "1.9 %"  # 7 / 368
    # The paper pooled over 01_01 and 13_29 only: (51 + 172) / 7341 hands R, (0 + 75) / 7341 feet R.
    assert rows["HandR farther than 100 mm"][1] == f"{100 * 223 / 7341:.1f} %"
    assert rows["FootR farther than 100 mm"][1] == f"{100 * 75 / 7341:.1f} %"
    # The command that made the run, from its config against configs/table1.yaml.
    assert "`jaxskel run configs/table1.yaml --set data.sequences=[01_01,13_29] --set data.frame_step=20`" in md
    assert "every 20th frame" in md


def test_a_dev_run_gets_no_paper_column(dev_run, configs_dir):
    run = report.load_run(dev_run, configs_dir)
    assert run.split == "development" and run.method == "paper"
    for md, first in ((report.table1_summary([run]), "Table 1"), (report.fig3_summary([run]), "Fig. 3")):
        assert _header(md, first) == [first, "dev, paper"]
        assert "paper" not in _header(md, first)
    rows = _rows(report.table1_summary([run]))
    assert rows["HandR farther than 100 mm"] == ["13.0 %"]
    assert "--set method=paper" in report.table1_summary([run])
    # The fixture's cmu_dev.yaml leaves cmu_dir at its default ($JAXSKEL_DATA/cmu): the run's folder is named.
    assert (
        run.command == "jaxskel run configs/cmu_dev.yaml --set method=paper --set data.cmu_dir=$JAXSKEL_DATA/cmu-dev "
        "--set data.sequences=[61_05] --set data.frame_step=10"
    )
    doc = report.table1_per_sequence(run)
    assert _header(doc, "sequence") == ["sequence", "frames", "FootR", "FootL", "HandR", "HandL"]


def test_test_and_dev_side_by_side_paper_beside_test_only(test_run, dev_run, configs_dir):
    runs = [report.load_run(dev_run, configs_dir), report.load_run(test_run, configs_dir)]
    header = _header(report.table1_summary(runs), "Table 1")
    assert header == ["Table 1", "test, default", "paper", "dev, paper"]
    fig3 = _rows(report.fig3_summary(runs))
    assert fig3["Head, median mm"] == ["41", "below 80", "55"]
    assert fig3["Knees L / R, median mm"] == [f"{41 + 11} / {41 + 12}", "below 80", f"{55 + 11} / {55 + 12}"]
    assert fig3["joint estimates within 50 mm"] == ["75.0 %", "more than 50 %", "61.0 %"]
    assert fig3["frames with every joint within 100 mm"] == ["70.0 %", "not given", "70.0 %"]


def test_fill_blocks_replaces_only_the_blocks():
    text = (
        "# Title\n\nBefore the block.\n<!-- results:table1 -->\nold table\n<!-- /results -->\n"
        "Between, kept.\n<!-- results:other -->\nnot ours\n<!-- /results -->\n"
        "<!-- results:runtime --><!-- /results -->\nAfter.\n"
    )
    new, filled = report.fill_blocks(text, {"table1": "| new |", "runtime": "fast"})
    assert filled == ["table1", "runtime"]
    assert "old table" not in new and "| new |" in new and "fast" in new
    assert new.startswith(
        "# Title\n\nBefore the block.\n<!-- results:table1 -->\n| new |\n<!-- /results -->\nBetween, kept.\n"
    )
    assert "<!-- results:other -->\nnot ours\n<!-- /results -->" in new
    assert new.endswith("<!-- results:runtime -->\nfast\n<!-- /results -->\nAfter.\n")
    again, _ = report.fill_blocks(new, {"table1": "| new |", "runtime": "fast"})
    assert again == new


def _bench(path: Path, cpus) -> Path:
    path.write_text(
        json.dumps(
            {
                "device": "cpu",
                "devices": ["TFRT_CPU_0"],
                "machine": "x86_64",
                "cpus": list(cpus),
                "quick": False,
                "stages": {
                    "render": {"ms_per_frame": 12.9, "peers": {"point_in_polygon_rasterise_ms": 32.0}},
                    "carve": {"jaxskel_ms": 6.2, "batched_ms": 5.6, "numpy_ms": 907.0},
                    "scoop": {"jaxskel_ms": 3.32, "kimimaro_ms": 63.4, "skimage_ms": 29.0},
                    "match": {"jaxskel_ms": 0.78, "paper_options_ms": 0.69},
                    "fit": {"jaxskel_ms": 1.04, "scipy_lm_ms": 5.3, "cmu": {"ms": 1.00, "init_ms": 0.61}},
                    "pipeline": {"ms_per_frame": 17.9, "fps": 55.9, "stage_ms": {"carve": 6.0}},
                },
            }
        )
    )
    return path


def test_runtime_table_from_bench_json(tmp_path, test_run, configs_dir):
    benches = [
        report.load_bench(_bench(tmp_path / "bench.json", (0, 1))),
        report.load_bench(_bench(tmp_path / "one.json", (0,))),
    ]
    md = report.runtime_summary(benches, [report.load_run(test_run, configs_dir)])
    assert _header(md, "stage") == [
        "stage",
        "`jaxskel bench`, cpu, 2 CPUs",
        "`jaxskel bench`, cpu, 1 CPU",
        "peers, same run",
        "in `jaxskel run` (test, default)",
        "paper (§4.5)",
    ]
    rows = _rows(md)
    assert rows["skeletal graph: scoop + prune"] == [
        "3.32 ms",
        "3.32 ms",
        "kimimaro 63.4 ms, scikit-image 29.0 ms",
        "4.90 ms",
        "6 ms",
    ]
    assert rows["fit, CMU frames"][0] == "1.00 ms" and rows["fit, CMU frames"][-1] == "below 1 ms"
    assert rows["whole estimator, one stream"][2] == "56 frames/s"
    assert "`jaxskel --cpus 1 bench --out one.json`" in md
    with pytest.raises(InputError, match="stages"):
        (tmp_path / "bad.json").write_text("{}")
        report.load_bench(tmp_path / "bad.json")


def test_main_writes_readme_blocks_and_results(tmp_path, test_run, dev_run, configs_dir):
    sweep = tmp_path / "runs" / "cameras"
    sweep.mkdir(parents=True)
    (sweep / "config.yaml").write_text(
        yaml.safe_dump(
            {**_config(name="cameras"), "experiment": "sweep", "sweep": {"key": "rig.n_cameras", "values": [4, 10]}}
        )
    )
    (sweep / "metrics.json").write_text(json.dumps({"sweep": "rig.n_cameras", "runs": {"4": {}, "10": {}}}))
    (sweep / "summary.md").write_text("| rig.n_cameras | frames |\n|---|---|\n| 4 | 977 |\n| 10 | 977 |\n")
    readme = tmp_path / "README.md"
    outside = "# jaxskel\n\nText the report must keep.\n"
    readme.write_text(
        outside + "<!-- results:table1 -->\nstale\n<!-- /results -->\n\nMore text.\n"
        "<!-- results:fig3 -->\n<!-- /results -->\n<!-- results:runtime -->\n<!-- /results -->\n"
    )
    results = tmp_path / "docs" / "results.md"
    code = report.main(
        [
            str(test_run),
            str(dev_run),
            str(sweep),
            "--bench",
            str(_bench(tmp_path / "bench.json", (0, 1))),
            "--readme",
            str(readme),
            "--results",
            str(results),
            "--configs",
            str(configs_dir),
        ]
    )
    assert code == 0
    text = readme.read_text()
    assert text.startswith(outside) and "\n\nMore text.\n" in text and "stale" not in text
    assert "| HandR farther than 100 mm | 2.7 % |" in text
    assert "| labelling: match | 0.78 ms |" in text
    doc = results.read_text()
    # Per sequence, with the paper's count for that sequence beside ours (test run only).
    rows = _rows(doc)
    assert rows["13_29"][:4] == ["230", "2 (0.9 %)", "75 (1.6 %)", "6 (2.6 %)"]
    assert rows["61_05"][:5] == ["100", "1 (1.0 %)", "2 (2.0 %)", "13 (13.0 %)", "4 (4.0 %)"]
    assert "## Sweep: `rig.n_cameras` (test, default)" in doc and "| 4 | 977 |" in doc
    assert "`jaxskel run configs/cameras.yaml" in doc
    assert "| ElbowR | 47 | 37–57 | 97 |" in doc  # 41 + 6 for the test run's total
    assert "## Benchmark details" in doc


def test_a_metrics_json_of_build_metrics_is_read(tmp_path, configs_dir):
    rng = np.random.default_rng(0)
    errors = rng.uniform(0, 60, size=(10, len(skeleton.JOINTS)))
    errors[:3, skeleton.JOINT_INDEX["HandR"]] = 150.0  # 3 of 10 right hands wrong
    metrics = evaluate.build_metrics(
        {"13_29": {"errors_mm": errors, "ok": np.ones(10, bool), "status": ["ok"] * 10}}, {"carve": 5.0, "total": 10.0}
    )
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps(metrics))
    (folder / "config.yaml").write_text(yaml.safe_dump(_config(sequences=("13_29",), step=1)))
    run = report.load_run(folder, configs_dir)
    assert _rows(report.table1_summary([run]))["HandR farther than 100 mm"][0] == "30.0 %"
    assert run.command == "jaxskel run configs/table1.yaml --set data.sequences=[13_29]"


def test_not_a_run_folder(tmp_path):
    with pytest.raises(InputError, match="metrics.json"):
        report.load_run(tmp_path)


def test_a_sub_command_of_the_jaxskel_command(tmp_path, test_run, configs_dir, capsys):
    import argparse

    parser = argparse.ArgumentParser(prog="jaxskel")
    report.add_subcommand(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["report", str(test_run), "--configs", str(configs_dir)])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "| HandR farther than 100 mm | 2.7 % |" in out and "| Fig. 3 |" in out


def test_runs_of_one_split_and_method_get_distinct_labels(tmp_path, test_run, configs_dir):
    other = tmp_path / "runs" / "test-every-10th"
    other.mkdir()
    for name in ("metrics.json", "config.yaml"):
        (other / name).write_bytes((test_run / name).read_bytes())
    runs = [report.load_run(test_run, configs_dir), report.load_run(other, configs_dir)]
    report.distinct_labels(runs)
    assert [r.label for r in runs] == ["test, default, table1, test", "test, default, table1, test-every-10th"]
