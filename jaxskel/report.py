"""Results tables in Markdown from run folders: ``python -m jaxskel.report RUN_DIR ... --readme README.md``.

Reads what ``jaxskel run`` writes into a run folder (``config.yaml``: the resolved config;
``metrics.json``: :func:`jaxskel.evaluate.build_metrics`, or ``{"sweep", "runs"}`` and
``summary.md`` for a sweep) and the JSON of ``jaxskel bench --out FILE`` (``--bench FILE``), and
writes

- the README's marker blocks ``<!-- results:table1 -->``, ``<!-- results:fig3 -->`` and
  ``<!-- results:runtime -->``, each closed by ``<!-- /results -->`` (the text between them is
  replaced, everything else is kept as it is);
- ``docs/results.md`` (``--results``), a generated file: the same tables, then per run the Table 1
  counts per sequence, the error of every joint, the shares within 50 / 100 mm per sequence and the
  frames' statuses, the sweeps' summaries and the benchmark's details.

Every table names the split of each run (test: the paper's Table 1 sequences in
``$JAXSKEL_DATA/cmu``; development: ``cmu-dev``) and the command that made it, rebuilt from the run's
``config.yaml`` (config name, frame step, method). The paper's figures stand beside ours only for runs
on the test split, computed over the same sequences as the run.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from jaxskel import evaluate
from jaxskel.errors import InputError
from jaxskel.skeleton import JOINTS, LIMB_JOINTS

# The paper's Table 1 rows without its "Average" (sums over all ten sequences).
PAPER_TABLE1 = {name: row for name, row in evaluate.PAPER_TABLE1.items() if name in evaluate.PAPER_SEQUENCES}
LIMBS = LIMB_JOINTS
# The paper's Fig. 3 and §4.5 statements.
PAPER_MEDIAN = "below 80"
PAPER_JOINTS_WITHIN = {"50": "more than 50 %", "100": "more than 95 %"}
PAPER_RUNTIME = {
    "carve": "10 ms (GPU, GTX 280)",
    "scoop": "6 ms",
    "fit": "below 1 ms",
    "pipeline": "more than 30 frames/s",
}

SPLITS = {
    "test": "test split, the paper's Table 1 sequences in `cmu/`",
    "development": "development split, `cmu-dev/`",
    "builtin": "the built-in walk",
    "other": "CMU trials of neither split",
}
BLOCKS = ("table1", "fig3", "runtime")
BLOCK_RE = re.compile(r"(<!-- results:(?P<name>[a-z0-9_]+) -->)(?P<body>.*?)(<!-- /results -->)", re.S)
REPO_CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@dataclass
class Run:
    """One run folder: its resolved config and its metrics."""

    path: Path
    config: dict
    metrics: dict
    summary_md: str | None = None
    label: str = ""
    split: str = "other"
    command: str = ""
    sequences: tuple[str, ...] = field(default_factory=tuple)

    @property
    def is_sweep(self) -> bool:
        return "runs" in self.metrics and "total" not in self.metrics

    @property
    def method(self) -> str:
        return str(self.config.get("method") or "default")

    @property
    def frame_step(self) -> int:
        return int((self.config.get("data") or {}).get("frame_step") or 1)

    @property
    def total(self) -> dict:
        return self.metrics.get("total", {})

    @property
    def split_short(self) -> str:
        return {"development": "dev"}.get(self.split, self.split)


# ----------------------------------------------------------------------------- reading


class _Loader(yaml.SafeLoader):
    """YAML without implicit numbers, as jaxskel.config reads configs: ``01_01`` stays a trial name."""


_Loader.yaml_implicit_resolvers = {
    first: [
        (tag, regexp) for tag, regexp in resolvers if tag not in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")
    ]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.load(path.read_text(), Loader=_Loader)
    except yaml.YAMLError as err:
        raise InputError(f"{path}: not valid YAML ({err})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping of config sections, got {type(data).__name__}")
    return data


def load_run(folder: Path, configs_dir: Path | None = None) -> Run:
    """The run in ``folder`` (``metrics.json`` and ``config.yaml``; a sweep's ``summary.md`` too)."""
    folder = Path(folder)
    metrics_path, config_path = folder / "metrics.json", folder / "config.yaml"
    for path in (metrics_path, config_path):
        if not path.is_file():
            raise InputError(f"{folder}: expected a run folder of `jaxskel run` with {path.name}, it has none")
    try:
        metrics = json.loads(metrics_path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"{metrics_path}: not valid JSON ({err})") from None
    if not isinstance(metrics, dict) or not ("total" in metrics or "runs" in metrics):
        raise InputError(f"{metrics_path}: expected the metrics of `jaxskel run` (keys total/sequences, or sweep/runs)")
    config = _read_yaml(config_path)
    summary = folder / "summary.md"
    run = Run(folder, config, metrics, summary.read_text() if summary.is_file() else None)
    data = config.get("data") or {}
    run.sequences = tuple(str(s) for s in (data.get("sequences") or ()))
    if not run.sequences and "sequences" in metrics:
        run.sequences = tuple(metrics["sequences"])
    run.split = split_of(config, run.sequences)
    run.command = command_of(config, configs_dir if configs_dir is not None else REPO_CONFIGS)
    run.label = (
        f"{run.split_short}, {run.method}"
        if run.split in ("test", "development")
        else f"{run.config.get('name', folder.name)}, {run.method}"
    )
    return run


def distinct_labels(runs: Sequence[Run]) -> None:
    """Give runs that share a label (split and method) their config name, then their folder, too."""
    for extra in (lambda r: str(r.config.get("name", "")), lambda r: r.path.name):
        seen: dict[str, int] = {}
        for run in runs:
            seen[run.label] = seen.get(run.label, 0) + 1
        for run in runs:
            if seen[run.label] > 1:
                run.label = f"{run.label}, {extra(run)}"


def split_of(config: Mapping, sequences: Sequence[str]) -> str:
    """``test`` (every sequence is one of the paper's Table 1), ``development`` (the ``cmu-dev`` folder,
    or a config's ``data.split``), ``builtin`` or ``other``."""
    data = config.get("data") or {}
    if data.get("split"):
        return {"dev": "development", "table1": "test"}.get(str(data["split"]), str(data["split"]))
    if data.get("source") == "builtin":
        return "builtin"
    folder = Path(str(data.get("cmu_dir") or "cmu")).name
    if "dev" in folder:
        return "development"
    if sequences and all(s in PAPER_TABLE1 for s in sequences):
        return "test"
    return "other"


def _config_file(name: str, configs_dir: Path) -> Path | None:
    path = Path(configs_dir) / f"{name}.yaml"
    return path if path.is_file() else None


def _raw_config(path: Path, depth: int = 0) -> dict:
    """A config file's keys with its ``extends`` chain merged section by section (as jaxskel.config does)."""
    data = _read_yaml(path)
    parent = data.pop("extends", None)
    if parent and depth < 8:
        base = _raw_config(path.parent / parent, depth + 1)
        for key, value in data.items():
            if isinstance(value, dict) and isinstance(base.get(key), dict):
                base[key] = {**base[key], **value}
            else:
                base[key] = value
        return base
    return data


def _get(config: Mapping, dotted: str, missing=None):
    node = config
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return missing
        node = node[part]
    return node


# Keys a run of a repository config is usually subset or switched by; where the run differs from
# the file, the command gets a --set. Keys the file leaves out are compared with these defaults
# (other keys it leaves out, such as the method's grid, are not named).
COMMAND_KEYS = (
    "method",
    "data.cmu_dir",
    "data.sequences",
    "data.frame_step",
    "data.max_frames",
    "rig.n_cameras",
    "grid.fallback_shape",
)
COMMAND_DEFAULTS = {"method": "default", "data.frame_step": "1", "data.max_frames": None}
_ABSENT = object()


def _yaml_value(value) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(str(v) for v in value) + "]"
    return "null" if value is None else str(value)


def command_of(config: Mapping, configs_dir: Path) -> str:
    """``jaxskel run configs/NAME.yaml --set ...``: the config the run names, and the keys of
    :data:`COMMAND_KEYS` where the run's resolved config differs from that file (without the file:
    the method and the frame step)."""
    name = str(config.get("name") or "experiment")
    path = _config_file(name, configs_dir)
    base = _raw_config(path) if path is not None else {}
    parts = [f"jaxskel run configs/{name}.yaml"]
    for key in COMMAND_KEYS:
        value = _get(config, key, _ABSENT)
        wanted = _get(base, key, _ABSENT)
        if wanted is _ABSENT:
            if key not in COMMAND_DEFAULTS and key != "data.cmu_dir":
                continue
            wanted = COMMAND_DEFAULTS.get(key)
        if value is _ABSENT:
            value = COMMAND_DEFAULTS.get(key)
        if key == "data.cmu_dir":
            # The run's folder is resolved (absolute): compare the split's folder name; null is cmu/.
            have = None if value is None else Path(str(value)).name
            want = "cmu" if wanted is None else Path(str(wanted)).name
            if have is not None and have != want:
                parts.append(f"--set data.cmu_dir=$JAXSKEL_DATA/{have}")
            continue
        if _normal(value) != _normal(wanted):
            parts.append(f"--set {key}={_yaml_value(value)}")
    return " ".join(parts)


def _normal(value):
    if isinstance(value, (list, tuple)):
        return tuple(str(v) for v in value)
    return None if value is None else str(value)


def load_bench(path: Path) -> dict:
    path = Path(path)
    try:
        report = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(f"--bench {path}: expected the JSON of `jaxskel bench --out FILE` ({err})") from None
    if not isinstance(report, dict) or "stages" not in report:
        raise InputError(f"--bench {path}: expected the JSON of `jaxskel bench --out FILE` (no 'stages')")
    report["_path"] = str(path)
    return report


# ----------------------------------------------------------------------------- formatting


def _pct(rate) -> str:
    return "–" if rate is None or (isinstance(rate, float) and math.isnan(rate)) else f"{100 * rate:.1f} %"


def _mm(value) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.0f}"


def _ms(value) -> str:
    if value is None:
        return ""
    return f"{value:.2f} ms" if value < 10 else f"{value:.1f} ms"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], align: str | None = None) -> str:
    align = align or "l" + "r" * (len(header) - 1)
    rule = ["---:" if a == "r" else "---" for a in align]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(rule) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def paper_rates(sequences: Sequence[str]) -> tuple[int, dict[str, float]] | None:
    """The paper's Table 1 frames and limb error rates pooled over ``sequences`` (None if it has none of them)."""
    rows = [PAPER_TABLE1[s] for s in sequences if s in PAPER_TABLE1]
    if not rows:
        return None
    frames = sum(r[0] for r in rows)
    return frames, {limb: sum(r[1 + k] for r in rows) / frames for k, limb in enumerate(LIMBS)}


def _paper(sequences: Sequence[str]) -> tuple[int, dict[str, float]]:
    """:func:`paper_rates` of a test run's sequences, which are all in the paper's table."""
    rates = paper_rates(sequences)
    if rates is None:
        raise InputError(f"no sequence of {list(sequences)} is in the paper's Table 1")
    return rates


def _evaluations(runs: Sequence[Run]) -> list[Run]:
    return [r for r in runs if not r.is_sweep]


def _ordered(runs: Sequence[Run]) -> list[Run]:
    """Test runs first (default before other methods), then development, then the rest."""
    rank = {"test": 0, "development": 1}
    return sorted(runs, key=lambda r: (rank.get(r.split, 2), r.method != "default", r.method))


def _columns(runs: Sequence[Run]) -> list[tuple[str, Run | tuple[str, ...]]]:
    """Header and source of each column: a run, or the paper over a test run's sequences (placed after
    the last test run with those sequences)."""
    runs = _ordered(_evaluations(runs))
    columns: list[tuple[str, Run | tuple[str, ...]]] = []
    test_sets = []
    for run in runs:
        if run.split == "test" and run.sequences not in test_sets:
            test_sets.append(run.sequences)
    for i, run in enumerate(runs):
        columns.append((run.label, run))
        later = [r for r in runs[i + 1 :] if r.split == "test" and r.sequences == run.sequences]
        if run.split == "test" and not later:
            name = "paper" if len(test_sets) == 1 else f"paper ({', '.join(run.sequences)})"
            columns.append((name, run.sequences))
    return columns


def _run_notes(runs: Sequence[Run]) -> str:
    lines = []
    for run in _ordered(runs):
        total = run.total
        frames = total.get("frames") if total else None
        what = f"{frames} frames" if frames is not None else f"sweep of `{run.metrics.get('sweep')}`"
        step = _every(run.frame_step)
        lines.append(
            f"- **{run.label}**: `{run.command}`; {SPLITS.get(run.split, run.split)}, {step}, "
            f"method `{run.method}`, {what}"
        )
    return "\n".join(lines)


def _every(step: int) -> str:
    if step == 1:
        return "every frame"
    suffix = "th" if 10 <= step % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(step % 10, "th")
    return f"every {step}{suffix} frame"


def _paper_note(columns) -> str:
    if any(not isinstance(src, Run) for _, src in columns):
        return (
            "\nThe paper's column is its Table 1 pooled over the same sequences (its 06_04 is not in the "
            "data); it evaluated every frame."
        )
    return ""


def table1_summary(runs: Sequence[Run]) -> str:
    """Hands and feet farther than 100 mm, in % of frames: each run, and the paper beside test runs."""
    columns = _columns(runs)
    if not columns:
        return "_No evaluation run given._"
    rows = []
    frames_row = ["frames"]
    for _, src in columns:
        frames_row.append(str(src.total.get("frames", "")) if isinstance(src, Run) else str(_paper(src)[0]))
    rows.append(frames_row)
    for limb in LIMBS:
        row = [f"{limb} farther than 100 mm"]
        for _, src in columns:
            if isinstance(src, Run):
                row.append(_pct(src.total["limb_error_rate"].get(limb)))
            else:
                row.append(_pct(_paper(src)[1][limb]))
        rows.append(row)
    failed = ["failed frames"] + [str(src.total.get("failed", 0)) if isinstance(src, Run) else "" for _, src in columns]
    rows.append(failed)
    header = ["Table 1"] + [name for name, _ in columns]
    return (
        _table(header, rows)
        + "\n"
        + _paper_note(columns)
        + "\n\n"
        + _run_notes([s for _, s in columns if isinstance(s, Run)])
    )


# Fig. 3a's joints as the README shows them: the midline, then left / right pairs.
JOINT_ROWS = (
    ("Head", ("Head",)),
    ("Neck", ("Neck",)),
    ("Pelvis", ("Pelvis",)),
    ("Shoulders L / R", ("ShoulderL", "ShoulderR")),
    ("Elbows L / R", ("ElbowL", "ElbowR")),
    ("Hands L / R", ("HandL", "HandR")),
    ("Hips L / R", ("HipL", "HipR")),
    ("Knees L / R", ("KneeL", "KneeR")),
    ("Feet L / R", ("FootL", "FootR")),
)


def fig3_summary(runs: Sequence[Run]) -> str:
    """Median error per joint (mm; pairs as left / right) and the shares within 50 / 100 mm, each run
    and the paper's statements."""
    columns = _columns(runs)
    if not columns:
        return "_No evaluation run given._"
    rows = []
    for name, joints in JOINT_ROWS:
        row = [f"{name}, median mm"]
        for _, src in columns:
            if isinstance(src, Run):
                errors = src.total.get("joint_error_mm", {})
                row.append(" / ".join(_mm((errors.get(j) or {}).get("median")) for j in joints))
            else:
                row.append(PAPER_MEDIAN)
        rows.append(row)
    for key, text in (
        ("joints_within", "joint estimates within {} mm"),
        ("all_joints_within", "frames with every joint within {} mm"),
    ):
        for threshold in ("50", "100"):
            row = [text.format(threshold)]
            for _, src in columns:
                if isinstance(src, Run):
                    row.append(_pct((src.total.get(key) or {}).get(threshold)))
                else:
                    row.append(PAPER_JOINTS_WITHIN[threshold] if key == "joints_within" else "not given")
            rows.append(row)
    header = ["Fig. 3"] + [name for name, _ in columns]
    note = ""
    if any(not isinstance(src, Run) for _, src in columns):
        note = (
            '\nThe paper\'s Fig. 3b counts joint estimates ("how many joints are correctly classified"), '
            "so its shares stand beside ours of joint estimates; the share of frames whose every joint is "
            "within the threshold is stricter, and the paper gives none.\n"
        )
    return _table(header, rows) + "\n" + note + "\n" + _run_notes([s for _, s in columns if isinstance(s, Run)])


def _bench_label(bench: dict) -> str:
    cpus = len(bench.get("cpus") or ()) or "?"
    device = bench.get("device", "?")
    return f"`jaxskel bench`, {device}, {cpus} CPU" + ("" if cpus == 1 else "s")


def _stage(bench: dict, stage: str) -> dict:
    return (bench.get("stages") or {}).get(stage) or {}


# (row, stage, key path in the stage's entry, peer text from the same entry, the paper's §4.5 figure)
BENCH_ROWS = (
    (
        "render 10 silhouettes",
        "render",
        ("ms_per_frame",),
        lambda s: _peer(s, ("peers", "point_in_polygon_rasterise_ms"), "point in polygon"),
        "",
    ),
    ("carve, one frame", "carve", ("jaxskel_ms",), lambda s: _peer(s, ("numpy_ms",), "NumPy"), PAPER_RUNTIME["carve"]),
    ("carve, batched, per frame", "carve", ("batched_ms",), lambda s: "", ""),
    (
        "skeletal graph: scoop + prune",
        "scoop",
        ("jaxskel_ms",),
        lambda s: (
            _peer(s, ("kimimaro_ms",), "kimimaro")
            + ("" if "skimage_ms" not in s else ", " + _peer(s, ("skimage_ms",), "scikit-image"))
        ),
        PAPER_RUNTIME["scoop"],
    ),
    (
        "labelling: match",
        "match",
        ("jaxskel_ms",),
        lambda s: _peer(s, ("paper_options_ms",), "the paper's options"),
        "not given",
    ),
    ("fit, synthetic graphs", "fit", ("jaxskel_ms",), lambda s: _peer(s, ("scipy_lm_ms",), "SciPy MINPACK LM"), ""),
    (
        "fit, CMU frames",
        "fit",
        ("cmu", "ms"),
        lambda s: _peer(s, ("cmu", "init_ms"), "its initialisation"),
        PAPER_RUNTIME["fit"],
    ),
    (
        "whole estimator, one stream",
        "pipeline",
        ("ms_per_frame",),
        lambda s: "" if "fps" not in s else f"{s['fps']:.0f} frames/s",
        PAPER_RUNTIME["pipeline"],
    ),
)


def _dig(entry: Mapping, path: Sequence[str]):
    for key in path:
        if not isinstance(entry, Mapping) or key not in entry:
            return None
        entry = entry[key]
    return entry if isinstance(entry, (int, float)) else None


def _peer(stage: Mapping, path, name: str) -> str:
    value = _dig(stage, path)
    return "" if value is None else f"{name} {_ms(value)}"


RUN_STAGES = (
    ("carve", "carve, one frame"),
    ("scoop", "skeletal graph: scoop + prune"),
    ("match", "labelling: match"),
    ("fit", "fit, CMU frames"),
    ("total", "whole estimator, one stream"),
)


def runtime_summary(benches: Sequence[dict], runs: Sequence[Run] = ()) -> str:
    """Per-stage medians of each bench JSON (with the peers of its first), the stage medians of the first
    timed evaluation run, and the paper's §4.5."""
    timed = [r for r in _ordered(_evaluations(runs)) if (r.metrics.get("timing_ms") or {})]
    if not benches and not timed:
        return "_No bench JSON given: `jaxskel bench --out bench.json`, then `--bench bench.json`._"
    header = ["stage"] + [_bench_label(b) for b in benches]
    if benches:
        header.append("peers, same run")
    if timed:
        header.append(f"in `jaxskel run` ({timed[0].label})")
    header.append("paper (§4.5)")
    rows = []
    for name, stage, path, peer, paper in BENCH_ROWS:
        row = [name] + [_ms(_dig(_stage(b, stage), path)) for b in benches]
        if benches:
            row.append(peer(_stage(benches[0], stage)))
        if timed:
            timing = timed[0].metrics["timing_ms"]
            key = next((k for k, text in RUN_STAGES if text == name), None)
            row.append(_ms(timing.get(key)) if key else "")
        row.append(paper)
        if any(cell for cell in row[1:-1]):
            rows.append(row)
    notes = []
    for b in benches:
        cpus = b.get("cpus") or []
        notes.append(
            f"- {_bench_label(b)}: `{'jaxskel --cpus 1 bench' if len(cpus) == 1 else 'jaxskel bench'} --out "
            f"{Path(b['_path']).name}` on {b.get('machine', '?')} ({', '.join(b.get('devices') or []) or b.get('device')})"
            + (", `--quick`" if b.get("quick") else "")
        )
    if timed:
        notes.append(
            f"- in `jaxskel run`: the median stage times of `{timed[0].command}` (rendering between the stages, "
            "the workers' processes side by side)"
        )
    return (
        _table(header, rows) + "\n\nMedians after compilation. The paper timed carving on a GTX 280 GPU and the "
        "rest on one CPU thread.\n\n" + "\n".join(notes)
    )


# ----------------------------------------------------------------------------- docs/results.md


def table1_per_sequence(run: Run) -> str:
    header = ["sequence", "frames"] + [f"{limb}" for limb in LIMBS]
    with_paper = run.split == "test"
    if with_paper:
        header = (
            ["sequence", "frames"] + [x for limb in LIMBS for x in (f"{limb} ours", f"{limb} paper")] + ["paper frames"]
        )
    rows = []
    names = list(run.metrics.get("sequences", {})) + ["all"]
    for name in names:
        block = run.total if name == "all" else run.metrics["sequences"][name]
        row = [name, str(block.get("frames", ""))]
        paper = paper_rates(run.sequences if name == "all" else [name]) if with_paper else None
        for k, limb in enumerate(LIMBS):
            row.append(f"{block['limb_errors'][limb]} ({_pct(block['limb_error_rate'][limb])})")
            if with_paper:
                if paper is None:
                    row.append("–")
                else:
                    count = sum(
                        PAPER_TABLE1[s][1 + k]
                        for s in (run.sequences if name == "all" else [name])
                        if s in PAPER_TABLE1
                    )
                    row.append(f"{count} ({_pct(paper[1][limb])})")
        if with_paper:
            row.append("–" if paper is None else str(paper[0]))
        rows.append(row)
    return _table(header, rows, "ll" + "r" * (len(header) - 2))


def joints_table(run: Run) -> str:
    rows = []
    for joint in JOINTS:
        stats = run.total.get("joint_error_mm", {}).get(joint) or {}
        rows.append(
            [joint, _mm(stats.get("median")), f"{_mm(stats.get('p25'))}–{_mm(stats.get('p75'))}", _mm(stats.get("p95"))]
        )
    return _table(["joint", "median mm", "25th–75th", "95th"], rows)


def within_per_sequence(run: Run) -> str:
    rows = []
    blocks = list(run.metrics.get("sequences", {}).items()) + [("all", run.total)]
    for name, block in blocks:
        jw, aw = block.get("joints_within") or {}, block.get("all_joints_within") or {}
        rows.append(
            [
                name,
                str(block.get("frames", "")),
                _pct(jw.get("50")),
                _pct(jw.get("100")),
                _pct(aw.get("50")),
                _pct(aw.get("100")),
            ]
        )
    return _table(
        ["sequence", "frames", "joints ≤ 50 mm", "joints ≤ 100 mm", "frames, all ≤ 50 mm", "frames, all ≤ 100 mm"], rows
    )


def status_table(run: Run) -> str:
    rows = []
    blocks = list(run.metrics.get("sequences", {}).items()) + [("all", run.total)]
    for name, block in blocks:
        statuses = ", ".join(
            f"{k} {v}" for k, v in sorted((block.get("status_counts") or {}).items(), key=lambda kv: -kv[1])
        )
        grids = ", ".join(f"{k} {v}" for k, v in sorted((block.get("grid_counts") or {}).items()))
        rows.append([name, str(block.get("frames", "")), str(block.get("failed", 0)), statuses, grids])
    return _table(["sequence", "frames", "failed", "statuses", "grids"], rows, "lrrll")


def results_document(runs: Sequence[Run], benches: Sequence[dict], command: str) -> str:
    evaluations = _ordered(_evaluations(runs))
    sweeps = [r for r in runs if r.is_sweep]
    out = [
        "# Results",
        "",
        "<!-- Generated by jaxskel.report; edit the runs, not this file. -->",
        "",
        f"Written by `python -m jaxskel.report {command}` from the run folders of `jaxskel run` and the JSON of "
        "`jaxskel bench`. Splits: *test* is the paper's Table 1 sequences (`$JAXSKEL_DATA/cmu`), "
        "*development* the CMU trials of `$JAXSKEL_DATA/cmu-dev` (other subjects, not in Table 1), where parameters are chosen. The "
        "paper's figures stand beside ours only on the test split. A hand or foot is an error when it "
        "lies farther than 100 mm from the mocap joint; a frame without an estimate counts as an error "
        "for every limb and joint.",
        "",
    ]
    out += ["## Table 1: hands and feet", "", table1_summary(evaluations), ""]
    out += ["## Fig. 3: joint errors", "", fig3_summary(evaluations), ""]
    out += ["## Runtime", "", runtime_summary(benches, evaluations), ""]
    for run in evaluations:
        out += [
            f"## {run.label}: per sequence and per joint",
            "",
            f"{SPLITS.get(run.split, run.split)}. `{run.command}` (`{run.path}`).",
            "",
        ]
        out += ["### Table 1 per sequence", "", table1_per_sequence(run), ""]
        out += ["### Error per joint (mm, all frames)", "", joints_table(run), ""]
        out += ["### Within 50 / 100 mm per sequence", "", within_per_sequence(run), ""]
        out += ["### Statuses and grids", "", status_table(run), ""]
    for run in sweeps:
        out += [
            f"## Sweep: `{run.metrics.get('sweep')}` ({run.split_short}, {run.method})",
            "",
            f"{SPLITS.get(run.split, run.split)}. `{run.command}` (`{run.path}`). Limb errors in % of frames; "
            "`median_mm_max_joint`: the largest of the joints' median errors; `joints_within`: joint estimates "
            "within 50 / 100 mm; `within`: frames with every joint within it.",
            "",
        ]
        out += [(run.summary_md or "_No summary.md in the folder._").strip(), ""]
    for bench in benches:
        out += [
            f"## Benchmark details: {_bench_label(bench)}",
            "",
            f"`{bench['_path']}`, {bench.get('machine', '')}.",
            "",
        ]
        rows = []
        for stage, entry in (bench.get("stages") or {}).items():
            for key, value in _flat(entry):
                rows.append([stage, key, f"{value:.4g}"])
        out += [_table(["stage", "key", "value"], rows, "llr"), ""]
    return "\n".join(out).rstrip() + "\n"


def _flat(entry: Mapping, prefix: str = ""):
    for key, value in entry.items():
        if isinstance(value, Mapping):
            yield from _flat(value, f"{prefix}{key}.")
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield f"{prefix}{key}", value


# ----------------------------------------------------------------------------- README blocks


def blocks(runs: Sequence[Run], benches: Sequence[dict]) -> dict[str, str]:
    evaluations = _evaluations(runs)
    return {
        "table1": table1_summary(evaluations),
        "fig3": fig3_summary(evaluations),
        "runtime": runtime_summary(benches, evaluations),
    }


def fill_blocks(text: str, contents: Mapping[str, str]) -> tuple[str, list[str]]:
    """``text`` with each ``<!-- results:NAME -->...<!-- /results -->`` block's body replaced by
    ``contents[NAME]`` (blocks of other names are left alone); also the names filled."""
    filled = []

    def replace(match: re.Match) -> str:
        name = match.group("name")
        if name not in contents:
            return match.group(0)
        filled.append(name)
        return f"{match.group(1)}\n{contents[name].strip()}\n{match.group(4)}"

    return BLOCK_RE.sub(replace, text), filled


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The report's arguments, for ``python -m jaxskel.report`` and a ``jaxskel report`` sub-command."""
    parser.add_argument(
        "runs", nargs="+", metavar="RUN_DIR", help="run folders of `jaxskel run` (evaluations or sweeps)"
    )
    parser.add_argument(
        "--bench", action="append", default=[], metavar="JSON", help="JSON of `jaxskel bench --out` (repeatable)"
    )
    parser.add_argument("--readme", type=Path, help="fill this file's <!-- results:NAME --> blocks")
    parser.add_argument("--results", type=Path, help="write the full tables here (e.g. docs/results.md)")
    parser.add_argument(
        "--configs", type=Path, default=REPO_CONFIGS, help="the configs folder the runs name (default: the checkout's)"
    )
    return parser


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """``jaxskel report ...`` on the command's sub-parsers (``cli.build_parser``)."""
    parser = subparsers.add_parser(
        "report", help="results tables in Markdown from run folders (README blocks, docs/results.md)"
    )
    add_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def _command_line(args) -> str:
    parts = [str(p) for p in args.runs] + [f"--bench {b}" for b in args.bench]
    parts += [] if args.readme is None else [f"--readme {args.readme}"]
    parts += [] if args.results is None else [f"--results {args.results}"]
    return " ".join(parts)


def run(args) -> int:
    """Read the runs and benches named by ``args`` (:func:`add_arguments`) and write the tables."""
    runs = [load_run(Path(p), args.configs) for p in args.runs]
    distinct_labels(runs)
    benches = [load_bench(Path(p)) for p in args.bench]
    if args.readme is None and args.results is None:
        print("\n\n".join(blocks(runs, benches).values()))
        return 0
    if args.readme is not None:
        try:
            text = args.readme.read_text()
        except OSError as err:
            raise InputError(f"--readme {args.readme}: cannot read it ({err.strerror})") from None
        new, filled = fill_blocks(text, blocks(runs, benches))
        missing = [b for b in BLOCKS if b not in filled]
        if missing:
            print(
                f"jaxskel report: {args.readme} has no block " + ", ".join(f"<!-- results:{m} -->" for m in missing),
                file=sys.stderr,
            )
        args.readme.write_text(new)
        print(f"wrote {args.readme} ({', '.join(filled) or 'no blocks'})")
    if args.results is not None:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(results_document(runs, benches, _command_line(args)))
        print(f"wrote {args.results}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m jaxskel.report RUN_DIR ... [--bench JSON] [--readme README.md] [--results docs/results.md]``;
    without ``--readme`` and ``--results`` it prints the README's tables."""
    parser = add_arguments(
        argparse.ArgumentParser(prog="python -m jaxskel.report", description=__doc__.splitlines()[0])
    )
    return run(parser.parse_args(None if argv is None else list(argv)))


if __name__ == "__main__":
    try:
        sys.exit(main())
    except InputError as err:
        print(f"jaxskel report: error: {err}", file=sys.stderr)
        sys.exit(2)
