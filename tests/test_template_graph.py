"""The template graph G' (template_graph.py): D' along the bones or straight across the torso.

The synthetic body graphs and the references are those of test_match.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_match import ADULT_REST, adult_template

from jaxskel.skeleton import END_JOINTS, JOINT_INDEX, JOINTS


def test_template_descriptors_follow_the_template_geodesics():
    from jaxskel import template_graph

    template = adult_template()
    geo = template.geodesic_distances()
    ends = [JOINT_INDEX[j] for j in END_JOINTS]
    td = template_graph.template_descriptors(template, paths="bones")
    np.testing.assert_allclose(np.asarray(td.distances), geo[np.ix_(ends, ends)], atol=1e-6)
    order = np.asarray(td.order)
    assert order[0] == 0 and set(order[1:3]) == {1, 2} and set(order[3:]) == {3, 4}  # head, hands, feet
    np.testing.assert_allclose(np.asarray(td.rows), geo[np.ix_(ends, ends)][:, order], atol=1e-6)
    np.testing.assert_allclose(np.asarray(td.interior)[0], geo[JOINT_INDEX["Neck"], ends], atol=1e-6)
    np.testing.assert_allclose(np.asarray(td.interior)[1], geo[JOINT_INDEX["Pelvis"], ends], atol=1e-6)
    shifted = template_graph.template_descriptors(template, head_offset=0.1, foot_offset=0.05, paths="bones")
    expected = geo[np.ix_(ends, ends)] + np.array(
        [
            [0, 0.1, 0.1, 0.15, 0.15],
            [0.1, 0, 0, 0.05, 0.05],
            [0.1, 0, 0, 0.05, 0.05],
            [0.15, 0.05, 0.05, 0, 0.1],
            [0.15, 0.05, 0.05, 0.1, 0],
        ]
    )
    np.testing.assert_allclose(np.asarray(shifted.distances), expected, atol=1e-6)


def test_straight_template_paths_cross_the_torso_in_straight_lines():
    """D' with ``paths="straight"`` (the default), written out from the rest pose: each limb's own
    bones, plus the straight line between the two limbs' anchors (Head, shoulders, hips)."""
    from jaxskel import template_graph

    template = adult_template()
    p = {j: np.asarray(ADULT_REST[j], float) for j in JOINTS}
    dist = lambda a, b: float(np.linalg.norm(p[a] - p[b]))  # noqa: E731
    arm = {s: dist("Shoulder" + s, "Elbow" + s) + dist("Elbow" + s, "Hand" + s) for s in "LR"}
    leg = {s: dist("Hip" + s, "Knee" + s) + dist("Knee" + s, "Foot" + s) for s in "LR"}
    expected = {
        ("Head", "HandL"): dist("Head", "ShoulderL") + arm["L"],
        ("Head", "FootR"): dist("Head", "HipR") + leg["R"],
        ("HandL", "HandR"): arm["L"] + dist("ShoulderL", "ShoulderR") + arm["R"],
        ("HandL", "FootR"): arm["L"] + dist("ShoulderL", "HipR") + leg["R"],
        ("FootL", "FootR"): leg["L"] + dist("HipL", "HipR") + leg["R"],
    }
    td = template_graph.template_descriptors(template)
    got = np.asarray(td.distances)
    np.testing.assert_allclose(got, got.T, atol=1e-6)
    assert np.all(np.diag(got) == 0)
    for (a, b), want in expected.items():
        np.testing.assert_allclose(got[END_JOINTS.index(a), END_JOINTS.index(b)], want, atol=1e-6)
    # never longer than the bone paths (the torso is crossed straight), and the rows are re-sorted
    assert np.all(got <= np.asarray(template_graph.template_descriptors(template, paths="bones").distances) + 1e-6)
    order = np.asarray(td.order)
    np.testing.assert_allclose(np.asarray(td.rows), got[:, order], atol=1e-6)
    assert np.all(np.diff(got[0, order]) >= 0)
    from jaxskel.errors import InputError

    with pytest.raises(InputError, match="paths"):
        template_graph.template_descriptors(template, paths="curved")
