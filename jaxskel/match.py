"""End-node labelling of a skeletal graph (paper §3.2 and the interior nodes of §3.3).

The graph's end nodes are sorted by their geodesic distance to the root (the top of the head), the
matrix ``D`` of geodesic distances between them (eq. 1) is compared row by row with the template's
``D'`` by dynamic time warping (eqs. 2-3), the cost matrix ``C`` (eq. 4) is solved by the Hungarian
algorithm, left and right are decided from the body's own geometry, and the neck and pelvis are the
nodes whose distances to the five labelled end nodes best match the template's (eqs. 5-6).

:func:`label_graph` chains the stages, each in its own module:

1. :func:`jaxskel.assign.head_hypotheses` (jitted; :mod:`jaxskel.geodesic`, :mod:`jaxskel.dtw`):
   geodesics, ``D`` and ``C`` for every head hypothesis, fetched in one transfer;
2. :func:`jaxskel.assign.assign_hypotheses` and :func:`jaxskel.assign.choose_head` (NumPy/SciPy):
   the Hungarian assignment of each hypothesis and the head;
3. the scale normalisation: the template resized to the chosen head's graph, assigned again;
4. :func:`jaxskel.assign.reject`: the rejection rule;
5. :func:`jaxskel.sides.interior_and_sides` (jitted): left/right and the neck and pelvis nodes.

Where the defaults depart from the paper's letter, each departure is a named step that one
:class:`MatchOptions` value switches off (see there); :data:`PAPER_OPTIONS` with
``template_descriptors(template, paths="bones")`` is the paper's method. The template graph's own
departure, D' crossing the torso in straight lines (a voxel graph's centre line does not detour
through a neck or pelvis joint), is :func:`jaxskel.template_graph.template_descriptors`' ``paths``.

Static (a change recompiles): the padded size ``M``, ``max_end_nodes``, ``head_candidates``, the
local cost (name or callable), hard versus soft DTW, ``root_always_end``, ``normalize_scale``,
``left_right``, ``arm_axis``, ``arm_anchor``, ``interior_hands``, ``interior_on_paths``. Traced:
every float (``cost_param``, ``gamma``, ``scale_bounds``, the template's lengths);
``head_switch_ratio``, ``min_head_fill`` and the rejection thresholds act on the host.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Bool, Float, Int

from jaxskel.assign import (
    HeadHypotheses,
    assign_hypotheses,
    choose_head,
    head_hypotheses,
    hungarian,
    reject,
    resized_costs,
    root_may_be_head,
)
from jaxskel.dtw import resolve_cost
from jaxskel.errors import InputError
from jaxskel.geodesic import Geodesics, check_graph
from jaxskel.graph import PaddedGraph
from jaxskel.sides import ARM_ANCHORS, ARM_AXES, SideLabels, interior_and_sides
from jaxskel.skeleton import END_JOINTS, LABELLED_JOINTS, Template
from jaxskel.template_graph import TemplateDescriptors, template_descriptors


@dataclasses.dataclass(frozen=True)
class MatchOptions:
    """Parameters of :func:`label_graph` (a config's ``match`` section holds these keywords).

    Each addition to the paper is switched off by one value, noted under its field;
    :data:`PAPER_OPTIONS` switches them all off but left/right.
    """

    max_end_nodes: int = 12
    """End-node slots (static, >= 5). A graph with more end nodes keeps those with the longest
    terminal branches (status ``too_many_end_nodes``). The pipeline's pruned graphs have far fewer;
    the DTW work grows with the square of the slots."""

    cost: str | Callable = "abs"
    """The local DTW cost of eq. 3 (static): a name of :data:`jaxskel.dtw.LOCAL_COSTS` or a callable;
    ``"abs"`` is the paper's."""

    cost_param: float = 0.05
    """The local cost's parameter (traced; Huber's delta, metres; usually 0.01-0.2)."""

    gamma: float | None = None
    """Soft-DTW temperature (traced; metres for ``"abs"``, e.g. 0.01-1); None is the paper's hard DTW."""

    head_candidates: int = 3
    """Head hypotheses (static, 1 to ``max_end_nodes``): the root and the ``head_candidates - 1``
    end nodes nearest it along the graph each serve as the reference of §3.2's sort; each
    hypothesis' ``C`` is assigned and the summed cost of its matches scores it
    (:func:`jaxskel.assign.head_hypotheses`). When the arms are raised above the head a hand is the
    highest voxel, the root. 1 is the paper's assumption that the root is the head (off)."""

    head_switch_ratio: float | None = 0.6
    """Another hypothesis replaces the root as the head only when its summed cost is below this
    fraction of the root's (:func:`jaxskel.assign.choose_head`; usually 0.5-0.8): when the root is
    the head, a hand held against the body can imitate a head almost as well, so an outright
    minimum would often pick a hand. None (or 1): the cheapest hypothesis wins outright."""

    min_head_fill: float | None = 0.15
    """The root-fill rule (:func:`jaxskel.assign.root_may_be_head`): when the hull fills less than
    this share of the ball around the root (``label_graph``'s ``root_fill``; a crown fills about
    5/16, a raised hand far less), the root is no head and the cheapest other hypothesis wins
    whatever ``head_switch_ratio``. A share in [0, 1]; None: off."""

    head_is_root: bool = True
    """Each hypothesis' reference is its head and the Hungarian assigns the other end nodes to the
    four limbs. False lets eq. 4's assignment pick the head among all end nodes too (the paper's
    letter, off)."""

    reject_ratio: float | None = 0.6
    """Rejection by cost (:func:`jaxskel.assign.reject`): a match costing more than this fraction of
    its template row's cost against zeros is dropped (usually 0.5-1). None: off."""

    reject_depth: float | None = 0.5
    """Rejection by reach: a hand or foot whose distance to the head differs from the template's by
    more than this fraction of it is dropped (a hand's distance varies a lot on real graphs, hence
    loose; usually 0.3-0.6). None: off."""

    left_right: bool = True
    """Decide left and right from the body's geometry (:func:`jaxskel.sides.interior_and_sides`;
    static). False keeps the Hungarian's arbitrary sides (the paper leaves them to a post-processing
    step it does not describe)."""

    arm_axis: str = "feet"
    """How the arms' sides are judged (static): along the left axis from the legs' hinges
    (``"feet"``) or along the decided hip axis (``"hips"``); see :data:`jaxskel.sides.ARM_AXES`."""

    arm_anchor: str = "torso"
    """Where an arm's representative node is measured from (static): where it leaves the trunk
    (``"torso"``) or meets the other arm's path (``"partner"``)."""

    interior_hands: bool = False
    """Eq. 5's descriptor of the neck and pelvis includes the hands (static). False uses the head
    and feet only (the hands too when no foot is labelled): a hand held against the body shortens
    its paths and drags eq. 6's argmin off the trunk. True is the paper's."""

    root_always_end: bool = True
    """The root (top of the head) is an end node whatever its degree (static): the paper takes the
    seed as the head (§3.1), and a spurious bump at the crown must not take the head away."""

    normalize_scale: bool = True
    """Scale normalisation (static): once the head is chosen (on raw lengths), resize the template
    by the chosen head's distance to its farthest end node over the template's head-to-foot length
    (:func:`jaxskel.template_graph.graph_scale`) and assign again. Scaling each hypothesis before
    choosing would flatter a raised hand as the head. False compares raw lengths as the paper does."""

    scale_bounds: tuple[float, float] = (0.75, 1.33)
    """(low, high) limits of that scale (traced; positive, low <= high), so that a graph without
    feet (its farthest end node then a hand) is not shrunk to nonsense."""

    interior_on_paths: bool = True
    """Eq. 6's argmin only over the nodes on the paths from the head to the labelled end nodes
    (static): a node on a spurious branch can score well but is never a neck or pelvis. False: all
    nodes, as the paper does."""

    def __post_init__(self):
        if not isinstance(self.max_end_nodes, (int, np.integer)) or self.max_end_nodes < 5:
            raise InputError(f"max_end_nodes: expected an integer >= 5, got {self.max_end_nodes!r}")
        resolve_cost(self.cost)
        if self.gamma is not None and not (self.gamma > 0):
            raise InputError(f"gamma: expected a positive temperature or None, got {self.gamma!r}")
        if (
            not isinstance(self.head_candidates, (int, np.integer))
            or isinstance(self.head_candidates, bool)
            or not 1 <= self.head_candidates <= self.max_end_nodes
        ):
            raise InputError(
                f"head_candidates: expected an integer from 1 to max_end_nodes={self.max_end_nodes}, "
                f"got {self.head_candidates!r}"
            )
        for name in ("reject_ratio", "reject_depth", "head_switch_ratio"):
            value = getattr(self, name)
            if value is not None and not (value > 0):
                raise InputError(f"{name}: expected a positive number or None, got {value!r}")
        if self.min_head_fill is not None and not (
            isinstance(self.min_head_fill, (int, float))
            and not isinstance(self.min_head_fill, bool)
            and 0 <= self.min_head_fill <= 1
        ):
            raise InputError(f"min_head_fill: expected a share in [0, 1] or None, got {self.min_head_fill!r}")
        if self.arm_axis not in ARM_AXES:
            raise InputError(f"arm_axis: expected one of {ARM_AXES}, got {self.arm_axis!r}")
        if self.arm_anchor not in ARM_ANCHORS:
            raise InputError(f"arm_anchor: expected one of {ARM_ANCHORS}, got {self.arm_anchor!r}")
        bounds = self.scale_bounds
        if (
            not isinstance(bounds, (tuple, list))
            or len(bounds) != 2
            or not all(isinstance(b, (int, float, np.floating)) and not isinstance(b, bool) for b in bounds)
            or not (0 < bounds[0] <= bounds[1] < np.inf)
        ):
            raise InputError(
                f"scale_bounds: expected two positive numbers (low, high) with low <= high, got {bounds!r}"
            )
        object.__setattr__(self, "scale_bounds", (float(bounds[0]), float(bounds[1])))


#: The paper's method (§3.1-3.3): the root is the reference of the sort, eq. 4's Hungarian picks
#: every label including the head, raw lengths, no rejection, eq. 5 over all five end joints. Use it with
#: ``template_descriptors(template, paths="bones")``. (Left/right, which the paper leaves to a
#: post-processing step, stays on; so does ``interior_on_paths``.)
PAPER_OPTIONS = MatchOptions(
    head_candidates=1,
    min_head_fill=None,
    head_is_root=False,
    reject_ratio=None,
    reject_depth=None,
    normalize_scale=False,
    interior_hands=True,
)


#: Statuses of :class:`Labels`, most severe first.
STATUSES = ("invalid_graph", "too_few_end_nodes", "too_many_end_nodes", "rejected", "ok")


@dataclasses.dataclass(frozen=True, eq=False)
class Labels:
    """The labelling of one graph.

    ``nodes`` (7,): graph node index per :data:`LABELLED_JOINTS` (Head, HandL, HandR, FootL, FootR,
    Neck, Pelvis); -1 where no node was found. ``end_nodes`` (n,): the graph's kept end nodes in
    ascending distance to the root (the rows of ``cost_matrix``). ``spurious``: the end nodes left
    unmatched or rejected. ``cost_matrix`` (n, 5): C of eq. 4, columns in END_JOINTS order.
    ``match_costs`` (5,): C of each END_JOINT's match (NaN when none). ``status``: one of
    :data:`STATUSES`: ``ok``; ``rejected`` (a match failed the rejection rule, its joint is -1);
    ``too_many_end_nodes`` (more than ``max_end_nodes``; the longest branches were used);
    ``too_few_end_nodes`` (fewer than 5, e.g. arms against the body: each end node still gets its
    best joint, the others are -1, and eq. 6 uses the joints present); ``invalid_graph`` (not one
    tree rooted at node 0: all -1). ``num_end_nodes``: all end nodes of the graph. ``swapped``:
    (arms, legs) exchanged by the left/right rule; ``side_margins`` (2,): its evidence in metres.
    ``scale``: the template-to-graph scale used (1 without ``normalize_scale``). ``head_costs``
    (K,): the summed match cost of each head hypothesis (``MatchOptions.head_candidates``; NaN
    where the graph has fewer end nodes); ``hypothesis``: the one kept (0 = the root as the
    reference); ``cost_matrix`` is that hypothesis' C. ``left_axis`` (3,): the subject's left as the
    left/right rule found it from the legs' hinges (unit vector; zeros without feet or without the
    rule), for the fit's initial torso.
    """

    nodes: Int[np.ndarray, 7]
    end_nodes: Int[np.ndarray, n]
    spurious: Int[np.ndarray, s]
    cost_matrix: Float[np.ndarray, "n 5"]
    match_costs: Float[np.ndarray, 5]
    status: str
    num_end_nodes: int
    swapped: tuple[bool, bool] = (False, False)
    side_margins: Float[np.ndarray, 2] = dataclasses.field(default_factory=lambda: np.zeros(2))
    scale: float = 1.0
    head_costs: Float[np.ndarray, k] = dataclasses.field(default_factory=lambda: np.zeros(0))
    hypothesis: int = 0
    left_axis: Float[np.ndarray, 3] = dataclasses.field(default_factory=lambda: np.zeros(3))

    def node(self, joint: str) -> int:
        """The graph node labelled ``joint`` (one of LABELLED_JOINTS), -1 when missing."""
        if joint not in LABELLED_JOINTS:
            raise InputError(f"joint: expected one of {LABELLED_JOINTS}, got {joint!r}")
        return int(self.nodes[LABELLED_JOINTS.index(joint)])

    def positions(self, graph: PaddedGraph) -> Float[np.ndarray, "7 3"]:
        """World positions (metres) of the seven labelled nodes; NaN rows where missing."""
        points = np.asarray(graph.positions, dtype=np.float64)[np.maximum(self.nodes, 0)]
        return np.where((self.nodes >= 0)[:, None], points, np.nan)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


class _Choice(NamedTuple):
    """The kept head hypothesis on the host: its index, the row per END_JOINT, every hypothesis'
    summed cost, and the C, null costs and scale its assignment used."""

    hypothesis: int
    assign: Int[np.ndarray, 5]
    totals: Float[np.ndarray, K]
    costs: Float[np.ndarray, "n 5"]
    null_costs: Float[np.ndarray, 5]
    scale: float


def label_graph(
    graph: PaddedGraph,
    template: TemplateDescriptors | Template,
    options: MatchOptions = MatchOptions(),
    root_fill: float | None = None,
) -> Labels:
    """Label head, hands, feet, neck and pelvis of a skeletal graph (paper §3.2-3.3).

    Never raises for a bad graph in a batch: see ``Labels.status``.

    Arguments:
        graph: the padded skeletal graph (node 0 = the top of the head).
        template: the subject's :class:`~jaxskel.template_graph.TemplateDescriptors` (or a
            Template, converted on each call: precompute it for speed).
        options: :class:`MatchOptions`.
        root_fill: the share of the ball around the root that the hull fills
            (:attr:`jaxskel.scoop.ScoopResult.root_fill`; None or NaN: unknown); below
            ``options.min_head_fill`` the root is taken for no head.

    Returns:
        :class:`Labels`.
    """
    template = _checked(graph, template, options)
    geodesics, device_graph, found = _hypotheses(graph, template, options)  # eqs. 1-4, every head hypothesis
    if not found.valid:
        return _invalid_graph(found)
    choice = _choose_head(found, options, root_fill)  # eq. 4 per hypothesis, then the head
    if options.normalize_scale and int(found.count):
        choice = _resize_and_assign(choice, found, template, options)
    rejected = _reject(choice, found, options)
    sides = _sides(device_graph, geodesics, template, choice, options)  # left/right, eqs. 5-6
    return _labels(found, choice, rejected, sides)


def _checked(graph, template, options) -> TemplateDescriptors:
    """label_graph's arguments checked; the template as descriptors."""
    check_graph(graph)
    if isinstance(template, Template):
        template = template_descriptors(template)
    if not isinstance(template, TemplateDescriptors):
        raise InputError(f"template: expected TemplateDescriptors or a Template, got {type(template).__name__}")
    if not isinstance(options, MatchOptions):
        raise InputError(f"options: expected MatchOptions, got {type(options).__name__}")
    return template


def _fetch(tree):
    """A stage's typed result (a pytree of device arrays) on the host as NumPy arrays, in one call.

    On the CPU backend each array is read with ``np.asarray``: ``jax.device_get``'s asynchronous
    copies cost several times more per array there, which adds up over a frame's ~17 result arrays.
    """
    if jax.default_backend() == "cpu":
        return jax.tree_util.tree_map(np.asarray, tree)
    return jax.device_get(tree)


def _gamma(options: MatchOptions) -> float | None:
    # Python floats and NumPy arrays go to jit as they are (cheaper than making device arrays here).
    return None if options.gamma is None else float(options.gamma)


def _hypotheses(graph, template, options) -> tuple[Geodesics, PaddedGraph, HeadHypotheses]:
    """Step 1, eqs. 1-4 for each head hypothesis on the device; the host's share in one fetch."""
    n_hyp = min(options.head_candidates, options.max_end_nodes)
    geodesics, device_graph, found = head_hypotheses(
        graph,
        template,
        options.max_end_nodes,
        n_hyp,
        options.root_always_end,
        options.normalize_scale,
        _device_bounds(options.scale_bounds),
        options.cost,
        float(options.cost_param),
        _gamma(options),
    )
    return geodesics, device_graph, _fetch(found)


@functools.lru_cache(maxsize=16)
def _device_bounds(bounds: tuple[float, float]):
    # One (2,) device array per bounds: two Python floats would cost a conversion each per call.
    return jnp.asarray(bounds, jnp.float32)


def _choose_head(found: HeadHypotheses, options: MatchOptions, root_fill) -> _Choice:
    """Step 2, eq. 4's assignment of each hypothesis (raw lengths) and the head."""
    count = int(found.count)
    # ``found`` was fetched to the host (``_fetch``): NumPy arrays under the device-typed fields.
    costs = cast(np.ndarray, found.costs[:, :count].astype(np.float64))
    assigns, totals = assign_hypotheses(costs, count, options.head_is_root)
    best = (
        choose_head(totals, options.head_switch_ratio, root_may_be_head(root_fill, options.min_head_fill, count))
        if assigns
        else 0
    )
    assign = assigns[best] if assigns else np.full(len(END_JOINTS), -1, dtype=np.int64)
    null_costs = cast(np.ndarray, found.null_costs.astype(np.float64))
    return _Choice(best, assign, totals, costs[best], null_costs, float(found.scales[best]))


def _resize_and_assign(
    choice: _Choice, found: HeadHypotheses, template: TemplateDescriptors, options: MatchOptions
) -> _Choice:
    """Step 3 (``normalize_scale``): C with the template resized to the chosen head's graph, assigned again."""
    count = int(found.count)
    costs: np.ndarray
    null: np.ndarray
    if choice.hypothesis == 0:  # computed with the hypotheses (``found`` holds host arrays)
        costs = cast(np.ndarray, found.resized_costs[:count].astype(np.float64))
        null = cast(np.ndarray, found.resized_null_costs.astype(np.float64))
    else:
        order = found.orders[choice.hypothesis].astype(np.int64)
        resized = _fetch(
            resized_costs(
                found.end_matrix[np.ix_(order, order)].astype(np.float32),
                np.int32(count),
                template.rows,
                np.float32(choice.scale),
                options.cost,
                float(options.cost_param),
                _gamma(options),
            )
        )
        in_slots = np.empty(resized.costs.shape)
        in_slots[order] = resized.costs
        costs, null = in_slots[:count], resized.null_costs.astype(np.float64)
    assign, _ = hungarian(costs, count, choice.hypothesis if options.head_is_root else None)
    return choice._replace(assign=assign, costs=costs, null_costs=null)


def _reject(choice: _Choice, found: HeadHypotheses, options: MatchOptions) -> Bool[np.ndarray, 5]:
    """Step 4, the rejection rule (in place on ``choice.assign``); returns which joints lost their match."""
    count = int(found.count)
    head_slot = choice.assign[0] if choice.assign[0] >= 0 else 0
    from_head = found.end_matrix[head_slot, :count].astype(np.float64) if count else np.zeros(0)
    return reject(
        choice.costs,
        choice.assign,
        choice.null_costs,
        options.reject_ratio,
        from_head,
        found.head_distances.astype(np.float64) * choice.scale,
        options.reject_depth,
        options.head_is_root,
    )


def _sides(
    device_graph: PaddedGraph,
    geodesics: Geodesics,
    template: TemplateDescriptors,
    choice: _Choice,
    options: MatchOptions,
) -> SideLabels:
    """Step 5, left/right and the neck and pelvis nodes on the device; the result in one fetch."""
    return _fetch(
        interior_and_sides(
            device_graph,
            geodesics,
            template,
            choice.assign.astype(np.int32),
            options.left_right,
            options.arm_axis,
            options.arm_anchor,
            options.interior_hands,
            options.interior_on_paths,
            np.float32(choice.scale),
        )
    )


def _status(count: int, num_end_nodes: int, rejected) -> str:
    if count < len(END_JOINTS):
        return "too_few_end_nodes"
    if num_end_nodes > count:
        return "too_many_end_nodes"
    return "rejected" if rejected.any() else "ok"


def _labels(found: HeadHypotheses, choice: _Choice, rejected, sides: SideLabels) -> Labels:
    """Step 5's results and the assignment's as :class:`Labels`."""
    count = int(found.count)
    # ``found`` and ``sides`` were fetched to the host: NumPy arrays under the device-typed fields.
    ends = cast(np.ndarray, found.end_nodes[:count].astype(np.int64))
    final_assign = sides.assign.astype(np.int64)
    used = np.zeros(count, dtype=bool)
    used[final_assign[final_assign >= 0]] = True
    match_costs = np.array([choice.costs[r, j] if r >= 0 else np.nan for j, r in enumerate(final_assign)])
    return Labels(
        nodes=cast(np.ndarray, sides.nodes.astype(np.int64)),
        end_nodes=ends,
        spurious=ends[~used],
        cost_matrix=choice.costs,
        match_costs=match_costs,
        status=_status(count, int(found.num_end_nodes), rejected),
        num_end_nodes=int(found.num_end_nodes),
        swapped=(bool(sides.swaps[0]), bool(sides.swaps[1])),
        side_margins=cast(np.ndarray, sides.margins.astype(np.float64)),
        scale=choice.scale,
        head_costs=choice.totals,
        hypothesis=int(choice.hypothesis),
        left_axis=cast(np.ndarray, sides.left_axis.astype(np.float64)),
    )


def _invalid_graph(found: HeadHypotheses) -> Labels:
    count = int(found.count)
    ends = cast(np.ndarray, found.end_nodes[:count].astype(np.int64))  # host arrays (``_fetch``)
    return Labels(
        nodes=np.full(len(LABELLED_JOINTS), -1, dtype=np.int64),
        end_nodes=ends,
        spurious=ends,
        cost_matrix=cast(np.ndarray, found.costs[0, :count].astype(np.float64)),
        match_costs=np.full(len(END_JOINTS), np.nan),
        status="invalid_graph",
        num_end_nodes=int(found.num_end_nodes),
        head_costs=np.full(found.costs.shape[0], np.nan),
    )
