"""Metrics of the paper's §4: per-joint errors, Table 1 limb errors, Fig. 3 and Fig. 4 data.

Conventions (documented in the README):
- an error is the Euclidean distance in millimetres between an estimated joint and the ground-truth
  joint it models (``skeleton.CMU_JOINT_MAP``);
- a limb error (Table 1) is a hand or foot farther than ``LIMB_ERROR_MM`` (100 mm) from ground truth;
- a frame that failed (no estimate, status other than ok) counts as a limb error for every limb and
  as "not within" for every threshold, so failures never flatter the numbers; the per-joint error
  statistics are over the frames that have an estimate.
- Fig. 3b has two readings, both reported: ``joints_within`` is the share of all joint estimates
  (frames x joints) within a threshold, the paper's "how many joints are correctly classified"
  (its "on average, all joints are within 50 mm ... in more than half of all frames" is this share
  at 50 mm, the mean over joints of each joint's share of frames); ``all_joints_within`` is the
  stricter share of frames whose every joint is within it.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from jaxtyping import Float

from jaxskel.skeleton import JOINTS, LIMB_JOINTS

LIMB_ERROR_MM = 100.0
# Thresholds of the paper's Fig. 3b, reported in metrics.json.
WITHIN_THRESHOLDS_MM = (50, 100)
# The x axis of Fig. 3b.
CURVE_THRESHOLDS_MM = np.arange(0, 201, 5)

# The paper's Table 1: frames and limb errors per sequence (FootR, FootL, HandR, HandL). "Average"
# is its last row, the sums over all ten sequences (its percentages are of the 19,856 frames).
PAPER_TABLE1 = {
    "01_01": (2750, 0, 0, 51, 36),
    "02_01": (342, 0, 0, 10, 47),
    "02_05": (1854, 1, 0, 5, 85),
    "03_01": (431, 0, 0, 11, 5),
    "05_02": (1122, 8, 5, 5, 7),
    "06_04": (395, 1, 0, 6, 10),
    "13_17": (4839, 29, 28, 119, 48),
    "13_18": (2999, 37, 41, 162, 129),
    "13_29": (4591, 75, 96, 172, 90),
    "16_11": (533, 0, 0, 0, 0),
    "Average": (19856, 151, 170, 541, 457),
}
# The sequences of the paper's Table 1.
PAPER_SEQUENCES = tuple(name for name in PAPER_TABLE1 if name != "Average")


def joint_errors_mm(
    estimate: Float[np.ndarray, "F J 3"], truth: Float[np.ndarray, "F J 3"]
) -> Float[np.ndarray, "F J"]:
    """Per-frame, per-joint Euclidean error in millimetres (inputs in metres)."""
    return 1000.0 * np.linalg.norm(np.asarray(estimate) - np.asarray(truth), axis=-1)


def summarize(
    errors_mm: Float[np.ndarray, "F J"],
    ok: np.ndarray,
    statuses: Iterable[str] | None = None,
    grids: Iterable[str] | None = None,
) -> dict:
    """The metrics.json block of one sequence (or of all frames pooled).

    ``errors_mm`` rows of failed frames are ignored (they may hold NaN); ``ok`` marks frames with an
    estimate. ``grids``: each frame's fine grid shape ("96x96x128"; the fallback grid's where the
    first one cut the hull), counted in ``grid_counts``.
    """
    errors_mm = np.asarray(errors_mm, dtype=np.float64)
    ok = np.asarray(ok, dtype=bool)
    n = int(errors_mm.shape[0])
    good = errors_mm[ok]
    block: dict[str, Any] = {"frames": n, "evaluated": int(ok.sum()), "failed": int(n - ok.sum())}
    if statuses is not None:
        block["status_counts"] = dict(sorted(Counter(statuses).items()))
    if grids is not None:
        block["grid_counts"] = dict(sorted(Counter(g for g in grids if g).items()))
    limb_errors: dict[str, int] = {}
    for joint in LIMB_JOINTS:
        column = errors_mm[:, JOINTS.index(joint)]
        limb_errors[joint] = int(np.sum(~ok | (column > LIMB_ERROR_MM)))
    block["limb_errors"] = limb_errors
    block["limb_error_rate"] = {j: (limb_errors[j] / n if n else 0.0) for j in LIMB_JOINTS}
    stats: dict[str, dict[str, float | None]] = {}
    for j, joint in enumerate(JOINTS):
        column = good[:, j]
        if column.size:
            p25, median, p75, p95 = np.percentile(column, [25, 50, 75, 95])
            stats[joint] = {"median": float(median), "p25": float(p25), "p75": float(p75), "p95": float(p95)}
        else:
            stats[joint] = {"median": None, "p25": None, "p75": None, "p95": None}
    block["joint_error_mm"] = stats
    worst = _worst_joint_error(errors_mm, ok)
    block["all_joints_within"] = {str(t): (float(np.mean(worst <= t)) if n else 0.0) for t in WITHIN_THRESHOLDS_MM}
    shares = joints_within_curve(errors_mm, ok, WITHIN_THRESHOLDS_MM)
    block["joints_within"] = {str(t): float(v) for t, v in zip(WITHIN_THRESHOLDS_MM, shares, strict=True)}
    return block


def _worst_joint_error(errors_mm: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Largest joint error of each frame; infinite for failed frames and frames holding NaN."""
    if errors_mm.shape[0] == 0:
        return np.zeros(0)
    finite = np.where(np.isfinite(errors_mm), errors_mm, np.inf)
    return np.where(ok, finite.max(axis=1), np.inf)


def all_joints_within_curve(
    errors_mm: Float[np.ndarray, "F J"], ok: np.ndarray, thresholds=CURVE_THRESHOLDS_MM
) -> np.ndarray:
    """Fig. 3b: share of frames whose every joint is within each threshold (failed frames never are)."""
    worst = _worst_joint_error(np.asarray(errors_mm, dtype=np.float64), np.asarray(ok, bool))
    return np.array([np.mean(worst <= t) if worst.size else 0.0 for t in thresholds])


def joints_within_curve(
    errors_mm: Float[np.ndarray, "F J"], ok: np.ndarray, thresholds=CURVE_THRESHOLDS_MM
) -> np.ndarray:
    """Fig. 3b as the paper plots it: share of all joint estimates (frames x joints) within each
    threshold; every joint of a failed frame, and a NaN error, is not within."""
    errors_mm = np.asarray(errors_mm, dtype=np.float64)
    ok = np.asarray(ok, bool)
    if errors_mm.size == 0:
        return np.zeros(len(thresholds))
    errors = np.where(ok[:, None] & np.isfinite(errors_mm), errors_mm, np.inf)
    return np.array([np.mean(errors <= t) for t in thresholds])


def build_metrics(per_sequence: Mapping[str, Mapping], timing_ms: Mapping[str, float] | None = None) -> dict:
    """metrics.json from per-sequence arrays: each value has ``errors_mm (F,J)``, ``ok (F,)``, ``status``."""
    sequences = {}
    for name, seq in per_sequence.items():
        sequences[name] = summarize(seq["errors_mm"], seq["ok"], seq.get("status"), seq.get("grid"))
    if per_sequence:
        errors = np.concatenate(
            [np.asarray(s["errors_mm"], dtype=np.float64).reshape(-1, len(JOINTS)) for s in per_sequence.values()]
        )
        ok = np.concatenate([np.asarray(s["ok"], dtype=bool) for s in per_sequence.values()])
        statuses = [st for s in per_sequence.values() for st in (s.get("status") or [])]
        grids = [g for s in per_sequence.values() for g in (s.get("grid") or [])]
        total = summarize(errors, ok, statuses or None, grids or None)
    else:
        total = summarize(np.zeros((0, len(JOINTS))), np.zeros(0, bool))
    return {"sequences": sequences, "total": total, "timing_ms": dict(timing_ms or {})}


def paper_totals(sequences: Iterable[str]) -> tuple[int, ...] | None:
    """The paper's frames and limb errors summed over those of ``sequences`` in its Table 1 (None
    when there are none): over all ten, its "Average" row."""
    rows = [PAPER_TABLE1[s] for s in dict.fromkeys(sequences) if s in PAPER_SEQUENCES]
    return tuple(int(sum(column)) for column in zip(*rows, strict=True)) if rows else None


def _row(name: str, frames: int, limb_errors: Mapping, paper: tuple[int, ...] | None, covers: list[str]) -> dict:
    row = {"sequence": name, "frames": int(frames), "covers": covers}
    for joint in LIMB_JOINTS:
        row[joint] = int(limb_errors[joint])
        row[f"{joint}_pct"] = 100.0 * limb_errors[joint] / frames if frames else 0.0
    if paper is not None:
        row["paper_frames"] = paper[0]
        for k, joint in enumerate(LIMB_JOINTS):
            row[f"paper_{joint}"] = paper[1 + k]
            row[f"paper_{joint}_pct"] = 100.0 * paper[1 + k] / paper[0]
    return row


def _pooled(metrics: Mapping, names: list[str]) -> tuple[int, dict]:
    blocks = [metrics["sequences"][n] for n in names]
    return sum(b["frames"] for b in blocks), {j: sum(b["limb_errors"][j] for b in blocks) for j in LIMB_JOINTS}


def table1_rows(metrics: Mapping) -> list[dict]:
    """Rows of the paper's Table 1, ours with the paper's beside them only for the same sequences.

    One row per sequence of the run (the paper's numbers beside a Table 1 sequence, none beside any
    other), then, when the run has more than one sequence, pooled rows (frames and limb errors
    summed, percentages of the pooled frames, as the paper's "Average"): over the run's Table 1
    sequences beside the paper's sums over the same sequences (``Average`` when they are all ten,
    else ``Average (k of 10 Table 1 sequences)``), and over all the run's sequences without the
    paper's when that is another set (``Average (all n sequences)``; ``Average (n sequences)`` for
    a run without Table 1 sequences). ``covers``: the sequences a row pools.
    """
    names = list(metrics["sequences"])
    rows = []
    for name in names:
        block = metrics["sequences"][name]
        paper = PAPER_TABLE1[name] if name in PAPER_SEQUENCES else None
        rows.append(_row(name, block["frames"], block["limb_errors"], paper, [name]))
    if len(names) < 2:
        return rows
    table1 = [n for n in names if n in PAPER_SEQUENCES]
    if len(table1) > 1:
        label = (
            "Average"
            if set(table1) == set(PAPER_SEQUENCES)
            else f"Average ({len(table1)} of {len(PAPER_SEQUENCES)} Table 1 sequences)"
        )
        rows.append(_row(label, *_pooled(metrics, table1), paper_totals(table1), table1))
    if len(table1) < len(names):
        label = f"Average (all {len(names)} sequences)" if table1 else f"Average ({len(names)} sequences)"
        rows.append(_row(label, *_pooled(metrics, names), None, names))
    return rows


def _has_paper(rows: list[dict]) -> bool:
    return any("paper_frames" in row for row in rows)


def table1_markdown(metrics: Mapping) -> str:
    """Table 1 as Markdown: ours (count and %) per limb, and the paper's beside ours where
    :func:`table1_rows` gives them (no paper columns when no row has them)."""
    rows = table1_rows(metrics)
    paper = _has_paper(rows)
    if paper:
        head = "| sequence | frames | paper frames | " + " | ".join(f"{j} ours | {j} paper" for j in LIMB_JOINTS) + " |"
        lines = [head, "|" + "---|" * (3 + 2 * len(LIMB_JOINTS))]
    else:
        head = "| sequence | frames | " + " | ".join(f"{j} ours" for j in LIMB_JOINTS) + " |"
        lines = [head, "|" + "---|" * (2 + len(LIMB_JOINTS))]
    for row in rows:
        cells = [row["sequence"], str(row["frames"])]
        if paper:
            cells.append(str(row["paper_frames"]) if "paper_frames" in row else "–")
        for joint in LIMB_JOINTS:
            cells.append(f"{row[joint]} ({row[joint + '_pct']:.1f}%)")
            if paper:
                cells.append(
                    f"{row['paper_' + joint]} ({row['paper_' + joint + '_pct']:.1f}%)" if "paper_frames" in row else "–"
                )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table1_csv(metrics: Mapping) -> str:
    """Table 1 as CSV, the columns of :func:`table1_rows` (paper columns only when a row has them)."""
    rows = table1_rows(metrics)
    keys = ["sequence", "frames"] + [f"{j}{s}" for j in LIMB_JOINTS for s in ("", "_pct")]
    if _has_paper(rows):
        keys += ["paper_frames"] + [f"paper_{j}{s}" for j in LIMB_JOINTS for s in ("", "_pct")]
    out = [",".join(keys)]
    for row in rows:
        out.append(
            ",".join(
                "" if row.get(k) is None else (f"{row[k]:.3f}" if isinstance(row[k], float) else str(row[k]))
                for k in keys
            )
        )
    return "\n".join(out) + "\n"
