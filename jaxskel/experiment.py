"""Runner behind ``jaxskel run CONFIG``: evaluation, sweeps and runtime experiments.

Every run writes to its own folder: ``config.yaml`` (the resolved config, which repeats the run
exactly), ``metrics.json``, per-frame tables ``frames/<sequence>.csv``, ``errors.txt`` (each frame
that raised, with its message) and figures. Sweeps write one
such folder per value under the run folder plus ``summary.csv`` / ``summary.md`` side by side.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any, cast

import numpy as np

from jaxskel import batch, evaluate, viz
from jaxskel.config import ExperimentConfig, build, dump_config, load_config, to_dict
from jaxskel.errors import ConfigError
from jaxskel.skeleton import JOINTS

# The paper's §4.5 runtimes (GTX 280 GPU for carving, one i7 thread for the rest).
PAPER_TIMING_MS = {"carve": 10.0, "scoop": 6.0, "fit": 1.0}


def resolve(config: ExperimentConfig) -> ExperimentConfig:
    """The config with defaults made explicit (the CMU folder), so the written copy repeats the run."""
    data = config.data
    if data.source == "cmu":
        data = dataclasses.replace(data, cmu_dir=str(batch.resolve_cmu_dir(data.cmu_dir).resolve()))
    return dataclasses.replace(config, data=data)


def run_config(
    path: Path,
    overrides=(),
    out_dir: Path | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    config = resolve(load_config(path, overrides))
    out = Path(out_dir) if out_dir is not None else Path("runs") / config.name
    if config.experiment == "sweep":
        return run_sweep(config, out, scheduler=scheduler, workers=workers, progress=progress)
    return run_evaluation(config, out, scheduler=scheduler, workers=workers, progress=progress)


def run_evaluation(
    config: ExperimentConfig, out: Path, scheduler=None, workers=None, progress=True, figures: bool = True
) -> dict:
    """Evaluate ``config`` into ``out``: metrics.json, frames/*.csv, Table 1 and figures."""
    out.mkdir(parents=True, exist_ok=True)
    _check_resumable(config, out)
    dump_config(config, out / "config.yaml")
    per_sequence = batch.run_batch(
        config, out, workers=workers or config.workers, scheduler=scheduler, progress=progress
    )
    timing = batch.median_timing(per_sequence) if config.report_timing else {}
    metrics = evaluate.build_metrics(per_sequence, timing)
    _write_json(out / "metrics.json", metrics)
    errors = [
        f"{name} frame {frame}: {message}"
        for name, seq in per_sequence.items()
        for frame, message in zip(seq["frames"], seq["messages"], strict=True)
        if message
    ]
    (out / "errors.txt").write_text("".join(e + "\n" for e in errors))
    (out / "table1.md").write_text(evaluate.table1_markdown(metrics))
    (out / "table1.csv").write_text(evaluate.table1_csv(metrics))
    if figures:
        _figures(config, out, per_sequence, metrics)
    if progress:
        _print_summary(config, metrics, errors)
    return metrics


def _check_resumable(config: ExperimentConfig, out: Path) -> None:
    """A folder holding another config's partial results must not be mixed into this run."""
    previous = out / "config.yaml"
    if previous.is_file() and load_config(previous) != config:
        raise ConfigError(
            f"{out} holds results of a different config; choose another --out or delete it", path=previous
        )


def _figures(config, out: Path, per_sequence: dict, metrics: dict) -> None:
    figures = out / "figures"
    errors = np.concatenate([s["errors_mm"] for s in per_sequence.values()])
    ok = np.concatenate([s["ok"] for s in per_sequence.values()])
    if ok.any():
        viz.fig3a_boxplots(errors, ok, figures / "fig3a_joint_errors.png")
    viz.fig3b_within_curve(errors, ok, figures / "fig3b_joints_within.png")
    for name, seq in per_sequence.items():
        if name == "13_18" or len(per_sequence) == 1:
            hand = JOINTS.index("HandL")
            viz.fig4a_hand_over_time(
                seq["frames"] + 1,
                np.where(seq["ok"], seq["errors_mm"][:, hand], np.nan),
                figures / f"fig4a_handL_{name}.png",
                sequence=name,
            )
    if metrics["timing_ms"]:
        viz.runtime_bars(metrics["timing_ms"], figures / "runtime.png", PAPER_TIMING_MS)


def _print_summary(config, metrics, errors=()) -> None:
    total = metrics["total"]
    print(
        f"\n{config.name}: {total['frames']} frames, {total['failed']} failed, statuses {total.get('status_counts', {})}, "
        f"grids {total.get('grid_counts', {})}"
    )
    if errors:
        print(f"{len(errors)} frames raised; first: {errors[0]}")
    print(evaluate.table1_markdown(metrics))
    print(
        "median error per joint [mm]: "
        + ", ".join(
            f"{j} {total['joint_error_mm'][j]['median']:.0f}"
            for j in JOINTS
            if total["joint_error_mm"][j]["median"] is not None
        )
    )
    print(
        "joints within 50 / 100 mm: {:.1%} / {:.1%}; frames with all joints within: {:.1%} / {:.1%}".format(
            total["joints_within"]["50"],
            total["joints_within"]["100"],
            total["all_joints_within"]["50"],
            total["all_joints_within"]["100"],
        )
    )
    if metrics["timing_ms"]:
        print("median ms per frame: " + ", ".join(f"{k} {v:.1f}" for k, v in metrics["timing_ms"].items()))


def _write_json(path: Path, data) -> None:
    batch._atomic_write_bytes(path, (json.dumps(data, indent=2, sort_keys=False) + "\n").encode())


def sweep_configs(config: ExperimentConfig) -> list[tuple[str, ExperimentConfig]]:
    """(label, config) for every value of the sweep."""
    key, values = config.sweep.key, config.sweep.values
    if not key or not values:
        raise ConfigError("a sweep needs sweep.key and sweep.values", key="sweep")
    raw = to_dict(config)
    raw.pop("sweep")
    raw["experiment"] = "evaluate"
    runs = []
    for value in values:
        one = json.loads(json.dumps(raw))
        node = one
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        if isinstance(value, dict):
            node[parts[-1]] = {**(node.get(parts[-1]) or {}), **value}
            label = ",".join(f"{k}={v}" for k, v in value.items()) or "none"
        else:
            node[parts[-1]] = value
            label = str(value)
        one["name"] = f"{config.name}[{label}]"
        runs.append((label, build(ExperimentConfig, one, None)))
    return runs


def run_sweep(config: ExperimentConfig, out: Path, scheduler=None, workers=None, progress=True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    dump_config(config, out / "config.yaml")
    rows: list[dict[str, Any]] = []
    summary = {}
    for label, sub in sweep_configs(config):
        folder = out / _slug(f"{config.sweep.key}={label}")
        metrics = run_evaluation(sub, folder, scheduler=scheduler, workers=workers, progress=progress, figures=False)
        total = metrics["total"]
        summary[label] = total
        rows.append(
            {
                cast(str, config.sweep.key): label,  # sweep_configs raised without a key
                "frames": total["frames"],
                "failed": total["failed"],
                **{f"{j}_err_%": 100 * total["limb_error_rate"][j] for j in total["limb_error_rate"]},
                "median_mm_max_joint": max(
                    v["median"] for v in total["joint_error_mm"].values() if v["median"] is not None
                )
                if total["evaluated"]
                else float("nan"),
                "joints_within_50_%": 100 * total["joints_within"]["50"],
                "joints_within_100_%": 100 * total["joints_within"]["100"],
                "within_50_%": 100 * total["all_joints_within"]["50"],
                "within_100_%": 100 * total["all_joints_within"]["100"],
            }
        )
    keys = list(rows[0])
    (out / "summary.csv").write_text(
        "\n".join([",".join(keys)] + [",".join(_fmt(r[k]) for k in keys) for r in rows]) + "\n"
    )
    md = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    md += ["| " + " | ".join(_fmt(r[k]) for k in keys) + " |" for r in rows]
    (out / "summary.md").write_text("\n".join(md) + "\n")
    _write_json(out / "metrics.json", {"sweep": config.sweep.key, "runs": summary})
    if progress:
        print("\n" + "\n".join(md))
    return summary


def _fmt(value) -> str:
    return f"{value:.2f}" if isinstance(value, float) else str(value)


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "._=-," else "_" for c in text)


if __name__ == "__main__":
    from jaxskel.cli import main

    sys.exit(main(["run", *sys.argv[1:]]))
