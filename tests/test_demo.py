"""``jaxskel demo`` is ``jaxskel run configs/demo.yaml``: the same config, frames and figure names."""

import json
from pathlib import Path

import numpy as np
import pytest

from jaxskel import batch, demo, experiment
from jaxskel.config import load_config

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "configs" / "demo.yaml"


def test_the_demo_runs_configs_demo_yaml():
    assert demo.demo_config() == load_config(DEMO)
    assert demo.demo_config(6) == load_config(DEMO, ["rig.n_cameras=6"])


@pytest.mark.slow
def test_demo_and_run_evaluate_the_same_frames_into_the_same_files(tmp_path, monkeypatch):
    short = ["data.builtin_seconds=1.0", "data.frame_step=10", "report_timing=false"]
    monkeypatch.setattr(
        demo,
        "DEMO_YAML",
        demo.DEMO_YAML.replace("builtin_seconds: 4.0", "builtin_seconds: 1.0").replace(
            "frame_step: 4", "frame_step: 10"
        )
        + "report_timing: false\n",
    )
    shown = demo.run_demo(tmp_path / "demo", progress=False)
    ran = experiment.run_config(DEMO, overrides=short, out_dir=tmp_path / "run", workers=1, progress=False)
    assert shown == ran
    # The same frames with the same estimates (the per-frame stage times aside).
    a, b = (batch.read_frames_csv(tmp_path / name / "frames" / "builtin.csv") for name in ("demo", "run"))
    assert a["frames"].tolist() == b["frames"].tolist() and len(a["frames"]) >= 3
    assert a["status"] == b["status"]
    np.testing.assert_array_equal(a["errors_mm"], b["errors_mm"])
    figures = {p.name for p in (tmp_path / "demo" / "figures").iterdir()}
    assert figures == {p.name for p in (tmp_path / "run" / "figures").iterdir()} | {"frame.png"}
    assert json.loads((tmp_path / "demo" / "metrics.json").read_text()) == json.loads(
        (tmp_path / "run" / "metrics.json").read_text()
    )
