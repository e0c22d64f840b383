"""The one place that chains the stages: carve -> scoop -> prune -> match -> fit.

``PoseEstimator(rig, template, options)`` compiles the JAX stages once for a rig, grid and
template; calling it on a frame's silhouettes returns a :class:`PoseEstimate`. ``estimate_pose`` is
the one-call form. A frame never raises for what it shows (an empty scene, a person outside the
grid, arms against the body): it returns a status and, where the method can still decide, joints.

Statuses (``PoseEstimate.status``, the first problem met, in pipeline order):

- ``ok``: every stage succeeded.
- ``empty``: no occupied voxel in the capture area (empty silhouettes, or a person outside the
  rig's common field of view, :func:`jaxskel.carve.capture_grid`): no joints.
- ``outside_grid``: the hull reaches a side or the top of the fine grid, so the person most likely
  continues outside it (carving's ``cut``), and also that of the larger fallback grid where one is
  set (``PipelineOptions.fallback_grid_shape``); the frame goes on with what the grid holds.
- ``extra_volume``: carving found volume outside the fine grid that does not touch it (a second
  person or object, or ghost volume); the grid goes on the largest piece, the rest is left out
  and the frame goes on.
- ``too_many_nodes``: the graph exceeds ``max_nodes``: no joints.
- the labelling statuses of :class:`jaxskel.match.Labels`: ``invalid_graph`` (no joints),
  ``too_few_end_nodes`` (e.g. arms against the body: the joints that were labelled are used, the
  others come from the template's initial pose and the fit), ``too_many_end_nodes``, ``rejected``.
- ``fit_failed``: the solver did not converge (its result code is kept); the joints are its last
  iterate, which keeps the bone lengths.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np
from jaxtyping import Float

from jaxskel import carve, fit, fit_init, match, scoop
from jaxskel.camera import Rig
from jaxskel.config import build
from jaxskel.errors import InputError
from jaxskel.graph import DEFAULT_MAX_NODES, PaddedGraph, SkeletalGraph
from jaxskel.prune import (PRUNE_CUT_GAP, PRUNE_CUT_WEIGHT, PRUNE_FACTOR, PRUNE_MIN_END_NODES, PRUNE_MIN_LENGTH,
                           PRUNE_RISE_WEIGHT, PRUNE_UPPER_BODY, prune_graph)
from jaxskel.grid import PAPER_SHAPE, PAPER_VOXEL_SIZE, GridSpec
from jaxskel.skeleton import JOINT_INDEX, LABELLED_JOINTS, Template

STAGES = ("carve", "scoop", "match", "fit")
# Carving's statuses, as the pipeline names them.
CARVE_STATUS = {"ok": "ok", "empty": "empty", "cut": "outside_grid", "extra": "extra_volume"}
# The pipeline's weight of the fit's girdle prior (FitParams' own default is 0, off).
GIRDLE_PRIOR_WEIGHT = 1.0


@dataclasses.dataclass(frozen=True)
class PruneParams:
    """Keyword arguments of :func:`jaxskel.prune.prune_graph` (a config's ``prune`` section)."""

    prune_factor: float = PRUNE_FACTOR
    min_length: float = PRUNE_MIN_LENGTH
    min_end_nodes: int = PRUNE_MIN_END_NODES
    rise_weight: float = PRUNE_RISE_WEIGHT
    upper_body: float = PRUNE_UPPER_BODY
    cut_weight: float = PRUNE_CUT_WEIGHT
    cut_gap: float = PRUNE_CUT_GAP


# Pruned graphs of whole bodies have ~45 nodes (134 Table 1 frames: median 46, at most 61), so
# padding every graph to ``max_nodes`` = 256 made matching (M x M geodesics) and the fit's
# candidate search work on 5x more rows than there are nodes. A few fixed sizes keep the number
# of compilations small (one per size and stage).
SMALLEST_PADDED_SIZE = 64

# A frame cut by the paper's 1.44 x 1.44 x 1.92 m grid (raised hands above 1.92 m, arms spread
# wider than 1.44 m: 5.8 % of the Table 1 frames) is carved again on this grid of the same 15 mm
# voxels, 1.92 x 1.92 x 2.16 m, where every Table 1 frame fits. Scooping does not depend on where a
# grid sits, so a hull that fits both grids gives the same graph on either.
FALLBACK_GRID_SHAPE = (128, 128, 144)


def padded_sizes(max_nodes: int) -> tuple[int, ...]:
    """The padded graph sizes the estimator compiles for: 64, 128, ... doubling below ``max_nodes``,
    then ``max_nodes`` itself."""
    sizes, size = [], SMALLEST_PADDED_SIZE
    while size < max_nodes:
        sizes.append(size)
        size *= 2
    return tuple(sizes) + (int(max_nodes),)


def padded_size(n_nodes: int, max_nodes: int) -> int:
    """The smallest of :func:`padded_sizes` that holds ``n_nodes`` nodes (``n_nodes <= max_nodes``)."""
    return next(size for size in padded_sizes(max_nodes) if size >= n_nodes)


# A bent arm's elbow from the stub that pruning removed there (elbows_from_stubs). Measured on every
# 20th Table 1 frame, against session 10's estimates: of the 193 arms whose elbow was more than
# 10 cm off while hand and shoulder were within it, 133 had such a stub within 10 cm of the mocap
# elbow. Placing the elbow on it took the elbows farther than 10 cm from 17.1 / 16.7 % to 12.1 /
# 11.3 % of frames, and all joints within 10 cm from 65.7 to 71.5 %; on the frames between, not
# used to choose, 19.1 / 16.9 -> 13.6 / 12.4 % and 63.6 -> 69.3 %. A stub closer than 0.15 m
# (the side margin) to the other shoulder than to its own is a chest bump: without the margin
# 44 elbows within 10 cm were moved away from it, with it 7 (100 and 109 brought within).
# Tolerances of 0.04 / 0.08 m gave 67.6 / 67.1 % without the margin.
ELBOW_STUB_TOLERANCE = 0.06
ELBOW_STUB_SIDE_MARGIN = 0.15
ELBOW_STUB_REACH = 0.10


@dataclasses.dataclass(frozen=True)
class ElbowParams:
    """Where a fitted arm's elbow goes when pruning removed an end node at it (see
    :func:`elbows_from_stubs`).

    ``tolerance`` (m, 0: off): a removed end node is the elbow's stub when its distances to the
    fitted shoulder and hand differ from the upper arm's and the forearm's lengths by less than this
    in sum. ``side_margin`` (m): it must lie at least this much closer to its own shoulder than to
    the other one. ``reach`` (m): the elbow goes to the point of the arm's circle of possible
    elbows nearest the stub, which must lie within this distance of it.
    """

    tolerance: float = ELBOW_STUB_TOLERANCE
    side_margin: float = ELBOW_STUB_SIDE_MARGIN
    reach: float = ELBOW_STUB_REACH

    def __post_init__(self):
        for name in ("tolerance", "side_margin", "reach"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise InputError(f"ElbowParams.{name}: expected a finite number of metres >= 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class PipelineOptions:
    """Everything the estimator needs besides the rig and the template.

    ``grid_shape``/``voxel_size``: the fine grid (paper: 96 x 96 x 128 of 15 mm).
    ``fallback_grid_shape``: a larger grid of the same voxels, carved only for a frame whose hull the
    first grid cuts (default :data:`FALLBACK_GRID_SHAPE`; None: off, the paper's grid alone); the
    frame keeps the larger grid's result. ``carve``: keyword arguments of :func:`jaxskel.carve.make_carver`
    (for both grids). ``scoop``, ``prune``, ``match``, ``fit``: each
    stage's parameters. ``elbows``: the bent arms' elbows from pruned stubs, after the fit
    (:class:`ElbowParams`). ``max_nodes``: the largest padded graph size; each graph is padded to
    the smallest of :func:`padded_sizes` that holds it (static: one compilation per size).
    """

    grid_shape: tuple[int, int, int] = PAPER_SHAPE
    voxel_size: float = PAPER_VOXEL_SIZE
    fallback_grid_shape: tuple[int, int, int] | None = FALLBACK_GRID_SHAPE
    carve: tuple[tuple[str, Any], ...] = ()
    scoop: scoop.ScoopParams = scoop.ScoopParams()
    prune: PruneParams = PruneParams()
    match: match.MatchOptions = match.MatchOptions()
    # Scooped hulls of arms hanging by the torso have no upper arms: the girdle prior keeps the
    # shoulders where the initialisation put them (see FitParams.girdle_prior_weight). On every 70th
    # Table 1 frame a weight of 3 instead of 1 took the median shoulder error from 85/71 to 59/52 mm
    # but cost the hands and feet 2-5 mm and all joints within 10 cm fell from 22.6 % to 21.2 % of
    # frames; it also pulled a foot (walk) and the head (chair) of the synthetic hard frames of
    # tests/test_robustness.py past 10 cm (measured before the legs' left axis). 1 is kept.
    fit: fit.FitParams = fit.FitParams(girdle_prior_weight=GIRDLE_PRIOR_WEIGHT)
    max_nodes: int = DEFAULT_MAX_NODES
    elbows: ElbowParams = ElbowParams()

    def __post_init__(self):
        fallback = self.fallback_grid_shape
        if fallback is None:
            return
        grid = GridSpec(shape=tuple(self.grid_shape), voxel_size=self.voxel_size)  # validates both
        try:
            fallback = GridSpec(shape=fallback, voxel_size=self.voxel_size).shape
        except InputError as error:
            raise InputError(f"PipelineOptions.fallback_grid_shape: {error}") from None
        if any(f < g for f, g in zip(fallback, grid.shape)) or fallback == grid.shape:
            raise InputError(f"PipelineOptions.fallback_grid_shape: expected a grid larger than grid_shape {grid.shape} "
                             f"(at least as many voxels along each axis), or None, got {self.fallback_grid_shape!r}")
        object.__setattr__(self, "fallback_grid_shape", fallback)


def options_from_sections(grid_shape=PAPER_SHAPE, voxel_size=PAPER_VOXEL_SIZE, carve=None, scoop=None, prune=None,
                          match=None, fit=None, max_nodes: int = DEFAULT_MAX_NODES, path=None,
                          fallback_grid_shape=FALLBACK_GRID_SHAPE, elbows=None) -> PipelineOptions:
    """PipelineOptions from plain mappings (config sections), each validated against its stage's dataclass."""
    from jaxskel import fit as fit_module
    from jaxskel import match as match_module
    from jaxskel import scoop as scoop_module

    return PipelineOptions(
        grid_shape=tuple(grid_shape), voxel_size=float(voxel_size),
        fallback_grid_shape=None if fallback_grid_shape is None else tuple(fallback_grid_shape),
        carve=tuple(sorted((carve or {}).items())),
        scoop=build(scoop_module.ScoopParams, scoop or {}, path, "scoop."),
        prune=build(PruneParams, prune or {}, path, "prune."),
        match=build(match_module.MatchOptions, match or {}, path, "match."),
        fit=build(fit_module.FitParams, {"girdle_prior_weight": GIRDLE_PRIOR_WEIGHT, **(fit or {})}, path, "fit."),
        max_nodes=max_nodes,
        elbows=build(ElbowParams, elbows or {}, path, "elbows."),
    )


@dataclasses.dataclass(frozen=True, eq=False)
class PoseEstimate:
    """One frame's result.

    ``joints`` (15, 3) metres in JOINTS order, or None when the frame gave none (see ``status``).
    ``labels`` (:class:`jaxskel.match.Labels`), ``graph`` (the pruned :class:`SkeletalGraph`),
    ``grid`` (where the fine grid was placed), ``occupancy`` (the carved grid), ``fit_result``
    (optimistix code, 0 = success), ``times_ms`` per stage and in total.
    """

    joints: np.ndarray | None
    status: str
    labels: match.Labels | None
    graph: SkeletalGraph | None
    grid: GridSpec | None
    occupancy: np.ndarray | None
    carve_status: str
    scoop_status: str
    fit_result: int | None
    times_ms: dict

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclasses.dataclass(frozen=True)
class GraphEstimate:
    """The estimator's chain stopped before matching (:meth:`PoseEstimator.skeletal_graph`).

    ``carved``: the :class:`jaxskel.carve.CarveResult`; ``scooped``: the
    :class:`jaxskel.scoop.ScoopResult` (None when the carve was empty); ``graph``: the pruned
    :class:`jaxskel.graph.SkeletalGraph` (None without voxels); ``padded``: the graph padded to
    :func:`padded_size` rows (None without a graph or when it has more than ``max_nodes`` nodes);
    ``status``: the pipeline's name for what the frame shows so far (``ok``, ``empty``,
    ``outside_grid``, ``extra_volume``, ``too_many_nodes``).
    """

    carved: carve.CarveResult
    scooped: Any
    graph: SkeletalGraph | None
    padded: PaddedGraph | None
    status: str


class PoseEstimator:
    """The whole method for one rig and one subject template; compiled once, called per frame."""

    def __init__(self, rig: Rig, template: Template, options: PipelineOptions = PipelineOptions()):
        if not isinstance(rig, Rig):
            raise InputError(f"rig: expected a jaxskel.camera.Rig, got {type(rig).__name__}")
        if not isinstance(template, Template):
            raise InputError(f"template: expected a jaxskel.skeleton.Template, got {type(template).__name__}")
        if not isinstance(options, PipelineOptions):
            raise InputError(f"options: expected PipelineOptions, got {type(options).__name__}")
        self.rig = rig
        self.template = template
        self.options = options
        self.carver = carve.make_carver(rig, options.grid_shape, options.voxel_size, **dict(options.carve))
        self._fallback_carver = None
        self.descriptors = match.template_descriptors(template)

    @property
    def fallback_carver(self) -> carve.Carver | None:
        """The carver of ``options.fallback_grid_shape`` (None when off), built at its first use: most
        sequences never need it."""
        shape = self.options.fallback_grid_shape
        if shape is not None and self._fallback_carver is None:
            self._fallback_carver = carve.make_carver(self.rig, shape, self.options.voxel_size, **dict(self.options.carve))
        return self._fallback_carver

    def _carve(self, silhouettes) -> carve.CarveResult:
        carved = carve.carve_frame(silhouettes, self.carver)
        return self._recarve_if_cut(silhouettes, carved)

    def _recarve_if_cut(self, silhouettes, carved: carve.CarveResult) -> carve.CarveResult:
        """``carved`` itself, or the frame carved on the fallback grid when the first grid cut its hull."""
        if carved.status != "cut" or self.options.fallback_grid_shape is None:
            return carved
        return carve.carve_frame(silhouettes, self.fallback_carver)

    def __call__(self, silhouettes) -> PoseEstimate:
        return self.estimate(silhouettes)

    def estimate(self, silhouettes) -> PoseEstimate:
        """Estimate the pose of one frame from its silhouettes ``(C, H, W)`` (bool or 0/1 uint8)."""
        start = time.perf_counter()
        carved = self._carve(silhouettes)
        t_carve = time.perf_counter()
        return self._from_occupancy(carved, start, t_carve)

    def estimate_batch(self, silhouettes) -> list[PoseEstimate]:
        """Estimate frames ``(F, C, H, W)``: carving batched (vmap), the rest per frame."""
        start = time.perf_counter()
        carved = [self._recarve_if_cut(silhouettes[f], result) for f, result in enumerate(carve.carve_batch(silhouettes, self.carver))]
        per_frame_s = (time.perf_counter() - start) / max(1, len(carved))
        results = []
        for frame in carved:
            t0 = time.perf_counter()
            results.append(self._from_occupancy(frame, t0 - per_frame_s, t0))
        return results

    def skeletal_graph(self, silhouettes) -> GraphEstimate:
        """Carve, scoop and prune one frame ``(C, H, W)`` with this estimator's compiled stages and
        parameters, without matching or fitting (for studies of the graph or of the labelling)."""
        return self._graph(self._carve(silhouettes))

    def _graph(self, carved: carve.CarveResult) -> GraphEstimate:
        opts = self.options
        status = CARVE_STATUS[carved.status]
        if status == "empty":
            return GraphEstimate(carved, None, None, None, "empty")
        scooped = scoop.scoop_skeleton(carved.occupancy, carved.grid, opts.scoop)
        if scooped.status == scoop.STATUS_EMPTY:
            return GraphEstimate(carved, scooped, None, None, "empty")
        graph = prune_graph(scooped.graph, **dataclasses.asdict(opts.prune))
        if graph.n_nodes > opts.max_nodes:
            return GraphEstimate(carved, scooped, graph, None, "too_many_nodes" if status == "ok" else status)
        return GraphEstimate(carved, scooped, graph, graph.to_padded(padded_size(graph.n_nodes, opts.max_nodes)), status)

    def _from_occupancy(self, carved: carve.CarveResult, start: float, t_carve: float) -> PoseEstimate:
        opts = self.options
        occupancy, grid = carved.occupancy, carved.grid
        carve_status = CARVE_STATUS[carved.status]
        times = {"carve": 1000 * (t_carve - start)}

        def done(status, joints=None, labels=None, graph=None, scoop_status="", fit_result=None):
            times["total"] = 1000 * (time.perf_counter() - start)
            return PoseEstimate(joints, status, labels, graph, grid, occupancy, carve_status, scoop_status, fit_result, times)

        if carve_status == "empty":
            return done("empty")
        staged = self._graph(carved)
        t_scoop = time.perf_counter()
        times["scoop"] = 1000 * (t_scoop - t_carve)
        graph, padded, status = staged.graph, staged.padded, staged.status
        scoop_status = staged.scooped.status
        if graph is None or padded is None:
            return done(status, graph=graph, scoop_status=scoop_status)
        labels = match.label_graph(padded, self.descriptors, opts.match, root_fill=staged.scooped.root_fill)
        placed = place_head(graph, labels, grid, opts.scoop.crown_radius)
        if placed is not graph:
            graph, padded = placed, placed.to_padded(padded.positions.shape[0])
        t_match = time.perf_counter()
        times["match"] = 1000 * (t_match - t_scoop)
        if labels.status == "invalid_graph" or not (labels.nodes >= 0).any():
            return done(labels.status if status == "ok" else status, labels=labels, graph=graph, scoop_status=scoop_status)
        if status == "ok" and labels.status != "ok":
            status = labels.status
        joints, code = self._fit(graph, padded, labels, grid)
        if opts.elbows.tolerance > 0:  # off: no need to look for the removed end nodes
            joints = elbows_from_stubs(joints, self.template, pruned_ends(staged.scooped.graph, staged.graph), opts.elbows)
        times["fit"] = 1000 * (time.perf_counter() - t_match)
        if status == "ok" and code != 0:
            status = "fit_failed"
        return done(status, joints=joints, labels=labels, graph=graph, scoop_status=scoop_status, fit_result=code)

    def _fit(self, graph: SkeletalGraph, padded: PaddedGraph, labels: match.Labels, grid: GridSpec) -> tuple[np.ndarray, int]:
        labelled, mask = _labelled(padded, labels)
        _, result = fit.fit_from_labels(padded, self.template, labelled, mask, self.options.fit,
                                        left_axis=labels.left_axis.astype(np.float32),
                                        shoulder_axis=labels_chest_axis(graph, labels, grid))
        joints, code = jax.device_get((result.joints, result.result))
        return np.asarray(joints, dtype=np.float64), int(code)


def pruned_ends(scooped: SkeletalGraph, pruned: SkeletalGraph) -> Float[np.ndarray, "K 3"]:
    """Positions (K, 3) of the end nodes of ``scooped`` (the root aside) that pruning removed:
    those with no node of ``pruned`` at their position (pruning keeps a node's position as it is)."""
    ends = scooped.end_nodes()
    ends = ends[ends != 0]
    points = scooped.positions[ends]
    if points.shape[0] == 0 or pruned.n_nodes == 0:
        return points
    kept = (points[:, None, :] == pruned.positions[None, :, :]).all(axis=-1).any(axis=1)
    return points[~kept]


def _nearest_elbow(shoulder, hand, upper, fore, point):
    """The point at ``upper`` from the shoulder and ``fore`` from the hand (a circle about the
    shoulder-hand axis) nearest ``point``; None when the arm cannot reach or ``point`` is on the axis."""
    axis = hand - shoulder
    span = float(np.linalg.norm(axis))
    if span < 1e-9 or span > upper + fore or span < abs(upper - fore):
        return None
    axis = axis / span
    along = (upper * upper - fore * fore + span * span) / (2.0 * span)
    centre = shoulder + along * axis
    away = point - centre
    away = away - (away @ axis) * axis
    norm = float(np.linalg.norm(away))
    if norm < 1e-9:
        return None
    return centre + np.sqrt(max(upper * upper - along * along, 0.0)) * away / norm


def elbows_from_stubs(joints: Float[np.ndarray, "J 3"], template: Template, stubs: Float[np.ndarray, "K 3"],
                      params: ElbowParams = ElbowParams()) -> Float[np.ndarray, "J 3"]:
    """The fitted ``joints`` with each arm's elbow turned about the shoulder-hand axis to the stub
    that pruning removed at it, where there is one (``stubs``: :func:`pruned_ends`).

    Why: a bent arm pressed to the body (a boxing guard, fists at the chest) joins the torso in the
    hull, and its scooped graph leaves the elbow as a short stub beside the hand's. Pruning removes
    the stub (a graph has five end nodes), and the fit, drawn to an arm branch that runs straight
    from the chest to the hand, bends the elbow the wrong way. The stub still marks the elbow: a
    removed end node whose distances to the fitted shoulder and hand match the upper arm's and the
    forearm's lengths (within ``params.tolerance`` in sum), on the arm's own side (at least
    ``params.side_margin`` closer to its shoulder than to the other). The elbow goes to the point of
    the arm's circle of possible elbows nearest the best such stub (within ``params.reach`` of it),
    so every bone keeps its length. Measured: see :data:`ELBOW_STUB_TOLERANCE`.
    """
    joints = np.array(joints, dtype=np.float64)
    stubs = np.asarray(stubs, dtype=np.float64).reshape(-1, 3)
    if params.tolerance <= 0 or stubs.shape[0] == 0:
        return joints
    rest = template.rest_positions
    for side, other in (("L", "R"), ("R", "L")):
        s, e, h = (JOINT_INDEX[f"{name}{side}"] for name in ("Shoulder", "Elbow", "Hand"))
        upper, fore = float(np.linalg.norm(rest[e] - rest[s])), float(np.linalg.norm(rest[h] - rest[e]))
        shoulder, hand = joints[s], joints[h]
        to_shoulder = np.linalg.norm(stubs - shoulder, axis=1)
        to_other = np.linalg.norm(stubs - joints[JOINT_INDEX[f"Shoulder{other}"]], axis=1)
        score = np.abs(to_shoulder - upper) + np.abs(np.linalg.norm(stubs - hand, axis=1) - fore)
        for k in np.argsort(score, kind="stable"):
            if score[k] >= params.tolerance:
                break
            if to_other[k] - to_shoulder[k] < params.side_margin:
                continue
            elbow = _nearest_elbow(shoulder, hand, upper, fore, stubs[k])
            if elbow is not None and np.linalg.norm(elbow - stubs[k]) < params.reach:
                joints[e] = elbow
                break
    return joints


def place_head(graph: SkeletalGraph, labels: match.Labels, grid: GridSpec, reach: float) -> SkeletalGraph:
    """The graph with its head node moved to the crown (:func:`jaxskel.scoop.head_crown`, within
    ``reach`` metres: ``ScoopParams.crown_radius``) where the head was labelled at an end node other
    than the root; the graph itself otherwise (the root is placed at its crown by scooping).

    Why: the head's end node is then most often a remnant that a raised arm's scoops left below
    the top of the head. Measured on every 20th frame of the Table 1 sequences: 71 such heads, 10
    of them moved from more than 10 cm off the top of the head to within it, none the other way.
    """
    head = int(labels.nodes[0])
    if head <= 0 or reach <= 0 or graph.voxels.shape[0] == 0:
        return graph
    positions = graph.positions.copy()
    positions[head] = scoop.head_crown(graph, head, grid, reach)
    return dataclasses.replace(graph, positions=positions)


def fit_inputs(padded: PaddedGraph, labels: match.Labels, template: Template, shoulder_axis=None):
    """What the fit of one frame starts from: the labelled positions (7, 3) (zero where a label is
    missing), the label mask (7,) and the initial joints (15, 3) from the labels (and
    ``shoulder_axis``, :func:`labels_chest_axis`, when given)."""
    labelled, mask = _labelled(padded, labels)
    init = fit_init.init_joints_from_labels(labelled, template, graph=padded, label_mask=mask,
                                       left_axis=labels.left_axis.astype(np.float32), shoulder_axis=shoulder_axis)
    return labelled, mask, init


# The chest's cross-section: the hull's voxels 0.05-0.25 m below the neck node and within 0.20 m of
# it in the ground plane. Measured on every 20th frame of the Table 1 sequences, its long axis
# lies 3.2 degrees (median; 13.0 at the 90th percentile) from the mocap shoulders' line, the legs'
# hinges (Labels.left_axis) 7.9 (30.2): in 02_05 3.1 against 15.9 degrees; on the frames between
# 3.3 (13.0) against 7.6 (30.7). Slabs of 0.04-0.10 to 0.15-0.30 m and radii of 0.17-0.35 m gave
# 3.2-4.6 degrees.
CHEST_SLAB = (0.05, 0.25)
CHEST_RADIUS = 0.20
# Fewer voxels than this, or a cross-section whose long axis is less than this many times its
# short one (both in the variance's terms), give no axis.
CHEST_MIN_VOXELS = 50
CHEST_MIN_ELONGATION = 1.5


def chest_axis(voxels: Float[np.ndarray, "V 3"], neck: Float[np.ndarray, "3"], slab=CHEST_SLAB,
               radius: float = CHEST_RADIUS) -> Float[np.ndarray, "3"]:
    """The chest's left-right axis (3,), either sign, z up: the long axis in the ground plane of
    the hull's points ``voxels`` (world metres, e.g. voxel centres) that lie ``slab`` metres below
    ``neck`` and within ``radius`` of it horizontally; zeros where there are fewer than
    CHEST_MIN_VOXELS of them or their cross-section is nearly round (CHEST_MIN_ELONGATION).

    Why: the fit's shoulders otherwise turn with the torso's axis from the legs' hinges, and the
    upper body turns against the hips (a boxer's guard, a throw) while a stance turns the feet."""
    voxels = np.asarray(voxels, np.float64)
    neck = np.asarray(neck, np.float64)
    if voxels.ndim != 2 or voxels.shape[1:] != (3,) or neck.shape != (3,):
        raise InputError(f"chest_axis: expected voxels (V, 3) and neck (3,), got {voxels.shape} and {neck.shape}")
    # per coordinate, 1-D (NumPy's fastest layout for a few thousand points)
    x, y, below = voxels[:, 0] - neck[0], voxels[:, 1] - neck[1], neck[2] - voxels[:, 2]
    near = (below > slab[0]) & (below < slab[1]) & (x * x + y * y < radius * radius)
    if np.count_nonzero(near) < CHEST_MIN_VOXELS:
        return np.zeros(3)
    x, y = x[near], y[near]
    x, y = x - x.mean(), y - y.mean()
    sxx, syy, sxy = x @ x, y @ y, x @ y
    # the 2 x 2 scatter matrix's eigenvalues, and its long axis' angle
    half_gap = np.hypot(0.5 * (sxx - syy), sxy)
    long, short = 0.5 * (sxx + syy) + half_gap, 0.5 * (sxx + syy) - half_gap
    if long < CHEST_MIN_ELONGATION * short:
        return np.zeros(3)
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    return np.array([np.cos(angle), np.sin(angle), 0.0])


def labels_chest_axis(graph: SkeletalGraph, labels: match.Labels, grid: GridSpec) -> Float[np.ndarray, "3"]:
    """:func:`chest_axis` of the graph's voxels below its labelled neck node (float32, for the fit);
    zeros without a neck label or voxels (e.g. ``SkeletalGraph.from_padded``)."""
    neck = labels.node("Neck")
    if neck < 0 or graph.voxels.shape[0] == 0:
        return np.zeros(3, np.float32)
    neck = graph.positions[neck]
    # the slab's layers first, on the integer column: converting every voxel took 0.7 ms a frame
    origin_z, size = float(grid.origin[2]), grid.voxel_size
    z = graph.voxels[:, 2]
    low, high = (neck[2] - CHEST_SLAB[1] - origin_z) / size - 1.0, (neck[2] - CHEST_SLAB[0] - origin_z) / size
    layers = graph.voxels[(z >= low) & (z <= high)]
    return chest_axis(grid.index_to_world(layers), neck).astype(np.float32)


def _labelled(padded: PaddedGraph, labels: match.Labels):
    mask = labels.nodes >= 0
    return np.where(mask[:, None], labels.positions(padded), 0.0).astype(np.float32), mask


_CACHE: dict = {}


def estimate_pose(silhouettes, rig: Rig, template: Template, options: PipelineOptions = PipelineOptions()) -> PoseEstimate:
    """One frame, one call: builds (and keeps) the estimator for this rig, template and options."""
    key = (id(rig), id(template), options)
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = PoseEstimator(rig, template, options)
    return _CACHE[key](silhouettes)


def estimate_sequence(silhouettes_frames, rig: Rig, template: Template, options: PipelineOptions = PipelineOptions(),
                      batch_size: int = 8) -> list[PoseEstimate]:
    """Frames ``(F, C, H, W)`` (or an iterable of ``(C, H, W)``) with one compiled estimator."""
    estimator = PoseEstimator(rig, template, options)
    frames = list(silhouettes_frames)
    out = []
    for i in range(0, len(frames), batch_size):
        out += estimator.estimate_batch(np.stack(frames[i:i + batch_size]))
    return out


def labelled_positions(estimate: PoseEstimate) -> Float[np.ndarray, "7 3"]:
    """World positions of the seven labelled graph nodes (NaN where missing), LABELLED_JOINTS order."""
    out = np.full((len(LABELLED_JOINTS), 3), np.nan)
    if estimate.labels is None or estimate.graph is None:
        return out
    nodes = estimate.labels.nodes
    ok = nodes >= 0
    out[ok] = estimate.graph.positions[nodes[ok]]
    return out
