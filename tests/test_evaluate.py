"""Metrics against hand-computed answers."""

import numpy as np
import pytest

from jaxskel import evaluate
from jaxskel.skeleton import JOINTS

HAND_R = JOINTS.index("HandR")


def test_summarize_counts_limb_errors_and_failures():
    errors = np.full((4, len(JOINTS)), 20.0)
    errors[1, HAND_R] = 150.0          # a hand error
    errors[2, :] = np.nan               # a failed frame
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
    per_joint = [np.mean(np.where(ok, np.nan_to_num(errors[:, j], nan=np.inf), np.inf) <= 50) for j in range(len(JOINTS))]
    assert curve[2] == pytest.approx(np.mean(per_joint), rel=1e-12)
    assert evaluate.joints_within_curve(np.zeros((0, len(JOINTS))), np.zeros(0, bool), [50]).tolist() == [0.0]


def test_table1_has_paper_numbers_beside_ours():
    errors = np.zeros((10, len(JOINTS)))
    metrics = evaluate.build_metrics({"13_29": {"errors_mm": errors, "ok": np.ones(10, bool)}})
    rows = evaluate.table1_rows(metrics)
    assert rows[0]["paper_HandR"] == 172 and rows[-1]["sequence"] == "Average"
    md = evaluate.table1_markdown(metrics)
    assert "| 13_29 | 10 | 0 (0.0%) | 75 (1.6%)" in md
