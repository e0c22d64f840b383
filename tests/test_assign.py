"""The assignment (assign.py, eq. 4): head hypotheses, the root-fill rule, rejection, the head by the
Hungarian.

The synthetic body graphs and the references are those of test_match.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_match import (
    _check_labels,
    _drop_limb,
    _five,
    adult_template,
    body_graph,
    model_template_descriptors,
    pad,
)


def test_choose_head_skips_a_root_that_is_no_head():
    from jaxskel import assign

    nan = float("nan")
    # another hypothesis must cost under 0.6 of the root's to win; told that the root is no head,
    # the cheapest other wins outright, and the root only when no other exists
    assert assign.choose_head(np.array([1.0, 0.9, 0.95]), 0.6) == 0
    assert assign.choose_head(np.array([1.0, 0.5, 0.55]), 0.6) == 1
    assert assign.choose_head(np.array([1.0, 0.9, 0.95]), 0.6, root_is_head=False) == 1
    assert assign.choose_head(np.array([1.0, nan, 2.0]), 0.6, root_is_head=False) == 2
    assert assign.choose_head(np.array([1.0, nan, nan]), 0.6, root_is_head=False) == 0
    assert assign.choose_head(np.array([1.0]), 0.6, root_is_head=False) == 0


def test_a_thin_root_hands_the_head_to_another_hypothesis():
    """On a posed body graph rooted at the head, the root keeps the head unless the root's fill
    (ScoopResult.root_fill) says it is no head: then the cheapest other hypothesis wins."""
    from jaxskel import match, template_graph

    template = adult_template()
    graph, truth = body_graph(template, np.random.default_rng(7), jitter=0.003)
    td = template_graph.template_descriptors(template)
    for fill in (None, float("nan"), 0.31):
        labels = match.label_graph(graph, td, root_fill=fill)
        assert labels.hypothesis == 0 and labels.node("Head") == truth["Head"]
    thin = match.label_graph(graph, td, root_fill=0.05)
    assert thin.hypothesis == 1 + int(np.nanargmin(thin.head_costs[1:])) and thin.node("Head") != truth["Head"]
    off = match.label_graph(graph, td, match.MatchOptions(min_head_fill=None), root_fill=0.05)
    assert off.hypothesis == 0
    from jaxskel.errors import InputError

    with pytest.raises(InputError, match="min_head_fill"):
        match.MatchOptions(min_head_fill=1.5)


def test_a_stub_in_place_of_a_limb_is_rejected():
    from jaxskel import match, template_graph

    template = adult_template()
    td = template_graph.template_descriptors(template)
    rng = np.random.default_rng(9)
    positions, parent, node_of, truth, points = _drop_limb(template, rng, "HandL")
    # a 12 cm stub where the left arm would leave the torso
    positions, parent = list(positions), list(parent)
    shoulder = points["Neck"] + 0.7 * (points["ShoulderL"] - points["Neck"])
    anchor = int(np.argmin(np.linalg.norm(np.array(positions) - shoulder, axis=1)))
    for k in range(1, 5):
        positions.append(positions[anchor] + np.array([0, 0, -0.03 * k]))
        parent.append(anchor if k == 1 else len(positions) - 2)
    graph = pad(np.array(positions), np.array(parent))
    labels = match.label_graph(graph, td)
    assert labels.status == "rejected"
    assert _five(labels) == truth
    assert len(positions) - 1 in set(labels.spurious)
    loose = match.label_graph(graph, td, match.MatchOptions(reject_depth=None, reject_ratio=None))
    assert loose.status == "ok" and loose.node("HandL") == len(positions) - 1


def test_head_found_by_the_hungarian_when_asked():
    from jaxskel import match

    template = adult_template()
    graph, truth = body_graph(template, np.random.default_rng(12), jitter=0.0)
    options = match.MatchOptions(head_is_root=False, normalize_scale=False, reject_ratio=None, reject_depth=None)
    labels = match.label_graph(graph, model_template_descriptors(template), options)
    _check_labels(labels, graph, truth)
    assert labels.scale == 1.0


def test_root_fill_rule_and_its_exceptions():
    """The root is no head only when the fill is known, below the share, and all five end nodes are there."""
    from jaxskel import assign

    assert not assign.root_may_be_head(0.05, 0.15, 5)
    assert assign.root_may_be_head(0.30, 0.15, 5)
    assert assign.root_may_be_head(0.05, None, 5)  # the rule off
    assert assign.root_may_be_head(None, 0.15, 5) and assign.root_may_be_head(float("nan"), 0.15, 5)  # unknown
    assert assign.root_may_be_head(0.05, 0.15, 4)  # an end node missing: the root keeps the head


def test_scale_bounds_clip_the_template_scale():
    """``MatchOptions.scale_bounds`` limits the scale of ``normalize_scale``; (1, 1) is no resizing."""
    from jaxskel import match, template_graph
    from jaxskel.errors import InputError

    template = adult_template()
    td = template_graph.template_descriptors(template)
    graph, truth = body_graph(template, np.random.default_rng(4), jitter=0.005)
    free = match.label_graph(graph, td, match.MatchOptions(scale_bounds=(0.1, 10.0)))
    fixed = match.label_graph(graph, td, match.MatchOptions(scale_bounds=(1.0, 1.0)))
    raw = match.label_graph(graph, td, match.MatchOptions(normalize_scale=False))
    assert fixed.scale == 1.0 and free.scale != 1.0
    np.testing.assert_array_equal(fixed.cost_matrix, raw.cost_matrix)
    tight = match.label_graph(graph, td, match.MatchOptions(scale_bounds=(0.9, min(free.scale, 1.0) * 0.99 + 0.001)))
    assert tight.scale <= min(free.scale, 1.0) * 0.99 + 0.001 + 1e-7
    for bad in ((1.2, 0.8), (0.0, 1.0)):
        with pytest.raises(InputError, match="scale_bounds"):
            match.MatchOptions(scale_bounds=bad)
    for bad in ((1.0,), "wide"):  # the runtime type check, or MatchOptions' own
        with pytest.raises((InputError, TypeError)):
            match.MatchOptions(scale_bounds=bad)
