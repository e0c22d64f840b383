"""Left and right (sides.py): the legs' hinges and the arms' representatives, any facing.

The synthetic body graphs and the references are those of test_match.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_match import (
    BODY_EDGES,
    _check_labels,
    _five,
    adult_template,
    body_graph,
    model_template_descriptors,
    pad,
    random_pose,
    sample_tree,
)


@pytest.mark.parametrize("arm_axis", ["hips", "feet"])
def test_left_right_whichever_way_the_body_faces(arm_axis):
    """Mirror-image errors only: without the rule the sides are the Hungarian's arbitrary choice."""
    from jaxskel import match, template_graph

    template = adult_template()
    td = template_graph.template_descriptors(template)
    rng = np.random.default_rng(11)
    swaps = 0
    for _ in range(20):
        graph, truth = body_graph(template, rng, jitter=0.003, extreme=True)
        labels = match.label_graph(graph, td, match.MatchOptions(arm_axis=arm_axis))
        _check_labels(labels, graph, truth, check_interior=False)
        assert labels.swapped == tuple(bool(m < 0) for m in labels.side_margins)
        swaps += any(labels.swapped)
        unsided = match.label_graph(graph, td, match.MatchOptions(left_right=False))
        got = _five(unsided)
        assert {got["HandL"], got["HandR"]} == {truth["HandL"], truth["HandR"]}
        assert {got["FootL"], got["FootR"]} == {truth["FootL"], truth["FootR"]}
    assert swaps > 0  # the rule had something to correct


def test_left_axis_is_the_bodys_left():
    """``Labels.left_axis``, from the legs' hinges, points to the subject's left (the hip joints'
    horizontal axis) whatever the facing, within 45 degrees; without the rule it is zero."""
    from jaxskel import match, template_graph

    template = adult_template()
    td = template_graph.template_descriptors(template)
    rng = np.random.default_rng(12)
    for _ in range(12):
        points = random_pose(template, rng)
        positions, parent, _ = sample_tree(points, BODY_EDGES, "HeadTop", jitter=0.003, rng=rng)
        graph = pad(positions, parent)
        labels = match.label_graph(graph, td)
        hips = (np.asarray(points["HipL"]) - np.asarray(points["HipR"]))[:2]
        axis = labels.left_axis[:2]
        assert abs(np.linalg.norm(labels.left_axis) - 1.0) < 1e-5
        assert axis @ hips / (np.linalg.norm(axis) * np.linalg.norm(hips)) > np.cos(np.pi / 4)
    np.testing.assert_array_equal(match.label_graph(graph, td, match.MatchOptions(left_right=False)).left_axis, 0.0)


def test_interior_nodes_without_the_path_restriction():
    """``interior_on_paths=False`` takes eq. 6's argmin over every node, as the paper does: on a
    clean body graph the neck and pelvis are on the trunk either way, and the end-node labels are
    the same."""
    from jaxskel import match

    template = adult_template()
    td = model_template_descriptors(template)
    for seed in range(3):
        graph, truth = body_graph(template, np.random.default_rng(200 + seed), jitter=0.003)
        on = match.label_graph(graph, td)
        off = match.label_graph(graph, td, match.MatchOptions(interior_on_paths=False))
        np.testing.assert_array_equal(on.nodes[:5], off.nodes[:5])
        _check_labels(off, graph, truth)


def test_interior_and_sides_returns_its_typed_result():
    from jaxskel import geodesic, sides

    template = adult_template()
    td = model_template_descriptors(template)
    graph, truth = body_graph(template, np.random.default_rng(200), jitter=0.0)
    geo = geodesic.graph_geodesics(graph, max_end_nodes=12)
    slots = {int(n): s for s, n in enumerate(np.asarray(geo.end_nodes)) if n >= 0}
    # the truth's end nodes, with the arms and legs given the wrong sides
    assign = np.array([slots[truth[j]] for j in ("Head", "HandR", "HandL", "FootR", "FootL")], np.int32)
    result = sides.interior_and_sides(graph, geo, td, assign)
    assert isinstance(result, sides.SideLabels)
    assert np.asarray(result.swaps).tolist() == [True, True]
    assert [int(n) for n in np.asarray(result.nodes)[:5]] == [
        truth[j] for j in ("Head", "HandL", "HandR", "FootL", "FootR")
    ]
    np.testing.assert_allclose(np.linalg.norm(np.asarray(result.left_axis)), 1.0, atol=1e-5)
