"""Batch evaluation: metrics recomputed independently from the per-frame tables, resume, Dask, signals."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxskel import batch
from jaxskel.config import load_config

REPO = Path(__file__).resolve().parents[1]
TABLE1 = REPO / "configs" / "table1.yaml"
# Two sequences, every 50th frame, a few frames each: small enough for CI.
SMALL = ["data.sequences=[02_01, 16_11]", "data.frame_step=50", "data.max_frames=4", "report_timing=false"]


def _runner():
    from jaxskel import experiment

    return experiment


def _recompute(frames_csv: Path) -> dict:
    """Table 1 counts and Fig. 3b shares straight from the CSV text, without the package's metrics code."""
    with open(frames_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    joints = [k[4:] for k in rows[0] if k.startswith("err_")]
    out = {"frames": len(rows), "failed": sum(r["ok"] != "1" for r in rows), "limb_errors": {}}
    for limb in ("FootR", "FootL", "HandR", "HandL"):
        out["limb_errors"][limb] = sum(r["ok"] != "1" or float(r[f"err_{limb}"]) > 100.0 for r in rows)
    worst = [max(float(r[f"err_{j}"]) for j in joints) if r["ok"] == "1" else float("inf") for r in rows]
    out["within_100"] = sum(w <= 100.0 for w in worst) / len(rows)
    within = [r["ok"] == "1" and float(r[f"err_{j}"]) <= 100.0 for r in rows for j in joints]
    out["joints_within_100"] = sum(within) / len(within)
    ok_rows = [r for r in rows if r["ok"] == "1"]
    out["median_head"] = float(np.median([float(r["err_Head"]) for r in ok_rows])) if ok_rows else None
    # The error column must be the distance between the estimate and truth columns.
    for r in ok_rows:
        est = np.array([float(r[f"est_Head_{a}"]) for a in "xyz"])
        gt = np.array([float(r[f"gt_Head_{a}"]) for a in "xyz"])
        assert abs(1000 * np.linalg.norm(est - gt) - float(r["err_Head"])) < 1e-6
    return out


@pytest.mark.slow
def test_small_run_metrics_match_frames(cmu_dir, tmp_path):
    metrics = _runner().run_config(
        TABLE1, overrides=SMALL + [f"data.cmu_dir={cmu_dir}"], out_dir=tmp_path, workers=1, progress=False
    )
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(metrics))
    assert set(on_disk["sequences"]) == {"02_01", "16_11"}
    for name, block in on_disk["sequences"].items():
        independent = _recompute(tmp_path / "frames" / f"{name}.csv")
        assert block["frames"] == independent["frames"] == 4
        assert block["failed"] == independent["failed"]
        assert block["limb_errors"] == independent["limb_errors"]
        assert block["all_joints_within"]["100"] == pytest.approx(independent["within_100"])
        assert block["joints_within"]["100"] == pytest.approx(independent["joints_within_100"])
        if independent["median_head"] is not None:
            assert block["joint_error_mm"]["Head"]["median"] == pytest.approx(independent["median_head"])
    assert on_disk["total"]["frames"] == 8
    assert (tmp_path / "config.yaml").is_file() and (tmp_path / "table1.md").is_file()
    # The resolved config repeats the run: loading it gives the same config.
    assert load_config(tmp_path / "config.yaml").data.sequences == ("02_01", "16_11")


@pytest.mark.slow
def test_interrupted_run_resumes_without_redoing(cmu_dir, tmp_path, capsys):
    config = _runner().resolve(load_config(TABLE1, SMALL + [f"data.cmu_dir={cmu_dir}", "data.max_frames=2"]))

    class Stop(Exception):
        pass

    def stop_after_first(sequence):
        raise Stop(sequence)

    with pytest.raises(Stop):
        batch.run_batch(config, tmp_path, workers=1, progress=False, chunk_frames=1, on_chunk=stop_after_first)
    done = sorted((tmp_path / "chunks").rglob("*.npz"))
    assert len(done) == 1
    stamp = done[0].stat().st_mtime_ns
    seen = []
    capsys.readouterr()
    result = batch.run_batch(config, tmp_path, workers=1, progress=True, chunk_frames=1, on_chunk=seen.append)
    out, err = capsys.readouterr()
    assert f"resuming: 1 of 4 frames already done in {tmp_path}" in out
    assert "4/4" in err  # the bar counts the reused frame and the three evaluated now
    assert len(seen) == 3  # 2 sequences x 2 frames, one was already done
    assert done[0].stat().st_mtime_ns == stamp
    assert {s: len(r["frames"]) for s, r in result.items()} == {"02_01": 2, "16_11": 2}
    # A finished run resumed again evaluates nothing and says so.
    again = batch.run_batch(config, tmp_path, workers=1, progress=True, chunk_frames=1, on_chunk=seen.append)
    assert f"resuming: 4 of 4 frames already done in {tmp_path}" in capsys.readouterr().out
    assert len(seen) == 3
    for name in result:
        np.testing.assert_array_equal(again[name]["errors_mm"], result[name]["errors_mm"])


def test_resume_reuses_frames_saved_in_other_chunks(tmp_path, monkeypatch):
    """Frames on disk count whatever chunks held them (an earlier run with another chunk size): the
    run evaluates only the others, and the table has every evaluated frame once, in order."""
    config = load_config(REPO / "configs" / "demo.yaml", ["data.builtin_seconds=1.0", "data.frame_step=10"])
    frames = batch.evaluated_frames(config, batch.load_sequence("builtin", "builtin", None, 1.0)[1].shape[0])
    assert len(frames) >= 6
    evaluated = []

    def fake_chunk(chunk):
        evaluated.extend(chunk.frames)
        n = len(chunk.frames)
        return {
            "sequence": chunk.sequence,
            "frames": np.asarray(chunk.frames, np.int64),
            "status": np.full(n, "ok"),
            "estimate": np.zeros((n, 15, 3)) + np.asarray(chunk.frames)[:, None, None],
            "truth": np.zeros((n, 15, 3)),
            "times_ms": np.zeros((n, len(batch.STAGES))),
            "messages": np.full(n, ""),
            "grid": np.full(n, ""),
        }

    monkeypatch.setattr(batch, "process_chunk", fake_chunk)
    # An earlier run saved frames[0:3] in one chunk and frames[4] in another.
    batch.save_chunk(
        tmp_path / "chunks" / "builtin" / f"{frames[0]:06d}.npz", fake_chunk(batch.Chunk(config, "builtin", frames[:3]))
    )
    batch.save_chunk(
        tmp_path / "chunks" / "builtin" / f"{frames[4]:06d}.npz",
        fake_chunk(batch.Chunk(config, "builtin", frames[4:5])),
    )
    evaluated.clear()
    result = batch.run_batch(config, tmp_path, workers=1, progress=False, chunk_frames=2)
    assert evaluated == [frames[3]] + list(frames[5:])
    assert result["builtin"]["frames"].tolist() == list(frames)
    # The estimate of frame f sits f metres from the origin: each row holds its own frame's result.
    np.testing.assert_allclose(result["builtin"]["errors_mm"][:, 0], 1000 * np.sqrt(3) * np.asarray(frames))


@pytest.mark.slow
def test_dask_local_cluster_of_two_workers(cmu_dir, tmp_path):
    config = _runner().resolve(load_config(TABLE1, SMALL + [f"data.cmu_dir={cmu_dir}", "data.max_frames=2"]))
    local = batch.run_batch(config, tmp_path / "local", workers=1, progress=False, chunk_frames=1)
    dask = batch.run_batch(config, tmp_path / "dask", workers=2, scheduler="local", progress=False, chunk_frames=1)
    for name in local:
        assert local[name]["status"] == dask[name]["status"]
        np.testing.assert_array_equal(local[name]["errors_mm"], dask[name]["errors_mm"])


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_metrics(cmu_dir, tmp_path):
    """A real SIGKILL mid-run, then a restart: metrics.json equals an uninterrupted run's, bit for bit."""
    # 12 frames per sequence, one per chunk: the run is still busy when the first chunk lands.
    overrides = SMALL + [f"data.cmu_dir={cmu_dir}", "data.max_frames=12"]
    args = [sys.executable, "-m", "jaxskel.cli", "run", str(TABLE1), "--workers", "1", "--quiet"]
    for item in overrides:
        args += ["--set", item]
    env = {**os.environ, "JAXSKEL_CHUNK_FRAMES": "1"}
    killed = tmp_path / "killed"
    proc = subprocess.Popen(args + ["--out", str(killed)], env=env, cwd=REPO)
    deadline = time.time() + 300
    while time.time() < deadline and not list((killed / "chunks").rglob("*.npz")):
        time.sleep(0.01)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "metrics.json").exists()
    subprocess.run(args + ["--out", str(killed)], env=env, cwd=REPO, check=True)
    clean = tmp_path / "clean"
    subprocess.run(args + ["--out", str(clean)], env=env, cwd=REPO, check=True)
    assert (killed / "metrics.json").read_bytes() == (clean / "metrics.json").read_bytes()


@pytest.mark.slow
def test_frames_carved_on_the_fallback_grid_are_recorded(tmp_path):
    """A grid of 0.72 x 0.72 x 0.96 m cuts every frame of the built-in walk (a 1.7 m body): each
    frame is carved again on the 96 x 96 x 128 fallback, and the per-frame table and metrics say
    so; without the fallback every frame keeps the small grid and is ``outside_grid``."""
    demo = REPO / "configs" / "demo.yaml"
    small = ["data.builtin_seconds=1.0", "data.frame_step=10", "report_timing=false", "grid.shape=[48, 48, 64]"]
    with_fallback = _runner().run_config(
        demo,
        overrides=small + ["grid.fallback_shape=[96, 96, 128]"],
        out_dir=tmp_path / "fallback",
        workers=1,
        progress=False,
    )
    alone = _runner().run_config(
        demo, overrides=small + ["grid.fallback_shape=null"], out_dir=tmp_path / "alone", workers=1, progress=False
    )
    n = with_fallback["total"]["frames"]
    assert n == alone["total"]["frames"] >= 3
    assert with_fallback["total"]["grid_counts"] == {"96x96x128": n}
    assert "outside_grid" not in with_fallback["total"]["status_counts"]
    assert alone["total"]["grid_counts"] == {"48x48x64": n}
    assert alone["total"]["status_counts"] == {"outside_grid": n}
    with open(tmp_path / "fallback" / "frames" / "builtin.csv", newline="") as f:
        assert [row["grid"] for row in csv.DictReader(f)] == ["96x96x128"] * n
