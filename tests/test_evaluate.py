"""Metrics against hand-computed answers."""

import numpy as np
import pytest

from jaxskel import evaluate
from jaxskel.skeleton import JOINTS

HAND_R = JOINTS.index("HandR")


def test_summarize_counts_limb_errors_and_failures():
    errors = np.full((4, len(JOINTS)), 20.0)
    errors[1, HAND_R] = 150.0  # a hand error
    errors[2, :] = np.nan  # a failed frame
    ok = np.array([True, True, False, True])
    block = evaluate.summarize(errors, ok, ["ok", "ok", "empty", "ok"])
    assert block["frames"] == 4 and block["evaluated"] == 3 and block["failed"] == 1
    # The failed frame counts for every limb; frame 1 adds a right-hand error.
    assert block["limb_errors"] == {"FootR": 1, "FootL": 1, "HandR": 2, "HandL": 1}
    assert block["limb_error_rate"]["HandR"] == 0.5
    assert block["all_joints_within"] == {"50": 0.5, "100": 0.5}
    # 4 frames x 15 joints: the failed frame's 15 and frame 1's hand are not within 100 mm
    assert block["joints_within"] == {"50": (60 - 16) / 60, "100": (60 - 16) / 60}
    assert block["joint_error_mm"]["Head"]["median"] == 20.0
    assert block["joint_error_mm"]["HandR"]["p95"] == np.percentile([20.0, 150.0, 20.0], 95)
    assert block["status_counts"] == {"empty": 1, "ok": 3}


def test_curve_is_monotone_and_matches_thresholds():
    rng = np.random.default_rng(0)
    errors = rng.uniform(0, 200, size=(100, len(JOINTS)))
    ok = np.ones(100, bool)
    curve = evaluate.all_joints_within_curve(errors, ok)
    assert np.all(np.diff(curve) >= 0)
    assert curve[-1] == np.mean(errors.max(axis=1) <= 200)


def test_joints_within_curve_counts_joint_estimates():
    # 2 frames x 15 joints with known errors: frame 0 at 10 mm but its head at 60 mm, frame 1 at
    # 40 mm but its right hand NaN (no estimate for that joint); a third frame failed.
    errors = np.full((3, len(JOINTS)), 10.0)
    errors[0, 0] = 60.0
    errors[1] = 40.0
    errors[1, HAND_R] = np.nan
    ok = np.array([True, True, False])
    curve = evaluate.joints_within_curve(errors, ok, [5, 10, 50, 100])
    assert curve.tolist() == [0.0, 14 / 45, 28 / 45, 29 / 45]
    # The paper's reading is the mean over joints of each joint's share of frames.
    per_joint = [
        np.mean(np.where(ok, np.nan_to_num(errors[:, j], nan=np.inf), np.inf) <= 50) for j in range(len(JOINTS))
    ]
    assert curve[2] == pytest.approx(np.mean(per_joint), rel=1e-12)
    assert evaluate.joints_within_curve(np.zeros((0, len(JOINTS))), np.zeros(0, bool), [50]).tolist() == [0.0]


def _metrics(frames_and_hand_r_errors: dict) -> dict:
    """metrics of sequences given as name -> (frames, frames with a right-hand error of 150 mm)."""
    per_sequence = {}
    for name, (n, bad) in frames_and_hand_r_errors.items():
        errors = np.zeros((n, len(JOINTS)))
        errors[:bad, HAND_R] = 150.0
        per_sequence[name] = {"errors_mm": errors, "ok": np.ones(n, bool)}
    return evaluate.build_metrics(per_sequence)


def test_table1_has_paper_numbers_beside_ours():
    rows = evaluate.table1_rows(_metrics({"13_29": (10, 0)}))
    # One sequence: its row beside the paper's row for it, and no average.
    assert [r["sequence"] for r in rows] == ["13_29"]
    assert rows[0]["paper_frames"] == 4591 and rows[0]["paper_HandR"] == 172
    md = evaluate.table1_markdown(_metrics({"13_29": (10, 0)}))
    assert "| 13_29 | 10 | 4591 | 0 (0.0%) | 75 (1.6%)" in md
    assert "19856" not in md and "Average" not in md


def test_table1_average_of_a_subset_is_set_beside_the_paper_s_same_sequences():
    metrics = _metrics({"02_01": (10, 1), "16_11": (30, 3)})
    rows = evaluate.table1_rows(metrics)
    assert [r["sequence"] for r in rows] == ["02_01", "16_11", "Average (2 of 10 Table 1 sequences)"]
    average = rows[-1]
    # Ours pooled: 4 right-hand errors in 40 frames; the paper's pooled over 02_01 and 16_11 only:
    # 342 + 533 frames, 10 + 0 right-hand and 47 + 0 left-hand errors.
    assert (average["frames"], average["HandR"], average["HandR_pct"]) == (40, 4, 10.0)
    assert (average["paper_frames"], average["paper_HandR"], average["paper_HandL"]) == (875, 10, 47)
    assert average["paper_HandL_pct"] == pytest.approx(100 * 47 / 875)
    assert average["covers"] == ["02_01", "16_11"]
    md = evaluate.table1_markdown(metrics)
    assert (
        "| Average (2 of 10 Table 1 sequences) | 40 | 875 | 0 (0.0%) | 0 (0.0%) | 0 (0.0%) | 0 (0.0%) | 4 (10.0%) | 10 (1.1%)"
        in md
    )
    assert "19856" not in md


def test_table1_average_of_all_ten_sequences_is_the_paper_s_average():
    metrics = _metrics({name: (2, 0) for name in evaluate.PAPER_SEQUENCES})
    average = evaluate.table1_rows(metrics)[-1]
    assert average["sequence"] == "Average" and average["frames"] == 20
    assert (
        average["paper_frames"],
        *(average[f"paper_{j}"] for j in ("FootR", "FootL", "HandR", "HandL")),
    ) == evaluate.PAPER_TABLE1["Average"]


def test_table1_without_table1_sequences_has_no_paper_column():
    for names in (["builtin"], ["07_01", "08_02"]):
        metrics = _metrics({name: (5, 1) for name in names})
        rows = evaluate.table1_rows(metrics)
        assert not any(k.startswith("paper") for row in rows for k in row)
        md = evaluate.table1_markdown(metrics)
        csv = evaluate.table1_csv(metrics)
        assert "paper" not in md and "paper" not in csv
        assert md.splitlines()[0] == "| sequence | frames | FootR ours | FootL ours | HandR ours | HandL ours |"
    assert [r["sequence"] for r in rows] == ["07_01", "08_02", "Average (2 sequences)"]
    assert rows[-1]["HandR"] == 2 and rows[-1]["frames"] == 10


def test_table1_mixed_run_pools_the_table1_sequences_apart():
    """A Table 1 sequence and another: the paper's row beside the Table 1 sequence only, and the
    pooled row over both without the paper's numbers."""
    rows = evaluate.table1_rows(_metrics({"16_11": (4, 0), "07_01": (6, 3)}))
    assert [r["sequence"] for r in rows] == ["16_11", "07_01", "Average (all 2 sequences)"]
    assert "paper_frames" in rows[0] and "paper_frames" not in rows[1] and "paper_frames" not in rows[2]
    assert rows[2]["HandR"] == 3 and rows[2]["HandR_pct"] == 30.0
    rows = evaluate.table1_rows(_metrics({"16_11": (4, 0), "13_29": (4, 1), "07_01": (6, 3)}))
    assert [r["sequence"] for r in rows][-2:] == ["Average (2 of 10 Table 1 sequences)", "Average (all 3 sequences)"]
    assert rows[-2]["paper_frames"] == 533 + 4591 and "paper_frames" not in rows[-1]
    csv_text = evaluate.table1_csv(_metrics({"16_11": (4, 0), "07_01": (6, 3)}))
    header, first, second, _ = csv_text.splitlines()
    assert header.split(",")[-9] == "paper_frames"
    assert first.split(",")[-9] == "533" and second.split(",")[-9] == ""
