"""The stages in the paper's order: carve -> scoop -> prune -> match -> fit.

``PoseEstimator(rig, template, options)`` compiles the JAX stages once for a rig, grid and
template; calling it on a frame's silhouettes returns a :class:`PoseEstimate`. ``estimate_pose`` is
the one-call form. A frame never raises for what it shows (an empty scene, a person outside the
grid, arms against the body): it returns a status and, where the method can still decide, joints.

:class:`PipelineOptions` holds each stage's parameters; the additions to the paper's method are
named steps of :mod:`jaxskel.rules`, switched by those parameters. :data:`PAPER_OPTIONS` is the
paper's method alone (every addition off); ``PipelineOptions()`` is the default method.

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
from typing import Any, Literal

import jax
import numpy as np
from jaxtyping import Float

from jaxskel import carve, fit, fit_init, match, rules, scoop, template_graph
from jaxskel.camera import Rig
from jaxskel.errors import InputError
from jaxskel.graph import DEFAULT_MAX_NODES, PaddedGraph, SkeletalGraph
from jaxskel.grid import PAPER_SHAPE, PAPER_VOXEL_SIZE, GridSpec
from jaxskel.prune import (
    PRUNE_CUT_GAP,
    PRUNE_CUT_WEIGHT,
    PRUNE_FACTOR,
    PRUNE_MIN_END_NODES,
    PRUNE_MIN_LENGTH,
    PRUNE_RISE_WEIGHT,
    PRUNE_UPPER_BODY,
    prune_graph,
)
from jaxskel.rules import FALLBACK_GRID_SHAPE, ChestParams, ElbowParams
from jaxskel.skeleton import LABELLED_JOINTS, Template

STAGES = ("carve", "scoop", "match", "fit")
# Carving's statuses, as the pipeline names them.
CARVE_STATUS = {"ok": "ok", "empty": "empty", "cut": "outside_grid", "extra": "extra_volume"}
# The padded graph sizes start here (pruned graphs of whole bodies have a few tens of nodes) and
# double: a few fixed sizes keep the number of compilations small (one per size and stage).
SMALLEST_PADDED_SIZE = 64


def _count(value, low: int) -> bool:
    return bool(not isinstance(value, bool) and isinstance(value, (int, np.integer)) and value >= low)


@dataclasses.dataclass(frozen=True)
class CarveParams:
    """Keyword arguments of :func:`jaxskel.carve.make_carver` (a config's ``carve`` section), for
    the fine grid and the fallback grid alike.

    Attributes:
        min_views: cameras that must see a voxel for it to be occupied (1 to the rig's cameras;
            usually 2).
        block_capacity: candidate 8^3 blocks tested per frame (None: carving's own default); a
            frame with more is carved densely.
        sub_capacity: candidate sub-blocks tested per frame (None: 4 x ``block_capacity``).
    """

    min_views: int = carve.DEFAULT_MIN_VIEWS
    block_capacity: int | None = None
    sub_capacity: int | None = None

    def __post_init__(self):
        if not _count(self.min_views, 1):
            raise InputError(f"CarveParams.min_views: expected an integer >= 1, got {self.min_views!r}")
        for name in ("block_capacity", "sub_capacity"):
            value = getattr(self, name)
            if value is not None and not _count(value, 1):
                raise InputError(f"CarveParams.{name}: expected an integer >= 1 or None, got {value!r}")

    def keywords(self) -> dict:
        """The keyword arguments of ``make_carver``."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class PruneParams:
    """Keyword arguments of :func:`jaxskel.prune.prune_graph` (a config's ``prune`` section); see
    there for each. ``rise_weight=0`` and ``cut_weight=0`` rank branches by length alone, the
    paper's "remove very short branches"."""

    prune_factor: float = PRUNE_FACTOR
    min_length: float = PRUNE_MIN_LENGTH
    min_end_nodes: int = PRUNE_MIN_END_NODES
    rise_weight: float = PRUNE_RISE_WEIGHT
    upper_body: float = PRUNE_UPPER_BODY
    cut_weight: float = PRUNE_CUT_WEIGHT
    cut_gap: float = PRUNE_CUT_GAP

    def __post_init__(self):
        for name in ("prune_factor", "min_length", "rise_weight", "upper_body", "cut_weight", "cut_gap"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise InputError(f"PruneParams.{name}: expected a finite number >= 0, got {value!r}")
        if not _count(self.min_end_nodes, 0):
            raise InputError(f"PruneParams.min_end_nodes: expected an integer >= 0, got {self.min_end_nodes!r}")


@dataclasses.dataclass(frozen=True)
class TemplateParams:
    """The template graph G' that matching compares the graph with (:func:`jaxskel.template_graph.template_descriptors`).

    Attributes:
        paths: ``"straight"`` (the default: the torso crossed in straight lines between the limbs'
            anchors, as a scooped graph runs) or ``"bones"`` (the paper's: along the bones).
    """

    paths: Literal["straight", "bones"] = "straight"

    def __post_init__(self):
        if self.paths not in ("straight", "bones"):
            raise InputError(f"TemplateParams.paths: expected 'straight' or 'bones', got {self.paths!r}")


@dataclasses.dataclass(frozen=True)
class PipelineOptions:
    """Everything the estimator needs besides the rig and the template: one section per stage.

    ``grid_shape``/``voxel_size``: the fine grid (paper: 96 x 96 x 128 of 15 mm).
    ``fallback_grid_shape``: a larger grid of the same voxels, carved only for a frame whose hull the
    first grid cuts (:func:`jaxskel.rules.recarve_if_cut`; None: off, the paper's grid alone).
    ``max_nodes``: the largest padded graph size; each graph is padded to the smallest of
    :func:`padded_sizes` that holds it (static: one compilation per size). The sections:
    ``carve`` (:class:`CarveParams`), ``scoop`` (:class:`jaxskel.scoop.ScoopParams`; its
    ``crown_radius`` also places a head labelled away from the root, :func:`jaxskel.rules.place_head`),
    ``prune`` (:class:`PruneParams`), ``match`` (:class:`jaxskel.match.MatchOptions`), ``template``
    (:class:`TemplateParams`), ``chest`` (:class:`jaxskel.rules.ChestParams`), ``fit_init``
    (:class:`jaxskel.fit_init.InitParams`), ``fit`` (:class:`jaxskel.fit.FitParams`), ``elbows``
    (:class:`jaxskel.rules.ElbowParams`).
    """

    grid_shape: tuple[int, int, int] = PAPER_SHAPE
    voxel_size: float = PAPER_VOXEL_SIZE
    fallback_grid_shape: tuple[int, int, int] | None = FALLBACK_GRID_SHAPE
    max_nodes: int = DEFAULT_MAX_NODES
    carve: CarveParams = CarveParams()
    scoop: scoop.ScoopParams = scoop.ScoopParams()
    prune: PruneParams = PruneParams()
    match: match.MatchOptions = match.MatchOptions()
    template: TemplateParams = TemplateParams()
    chest: ChestParams = ChestParams()
    fit_init: fit_init.InitParams = fit_init.InitParams()
    fit: fit.FitParams = fit.FitParams()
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
            raise InputError(
                f"PipelineOptions.fallback_grid_shape: expected a grid larger than grid_shape {grid.shape} "
                f"(at least as many voxels along each axis), or None, got {self.fallback_grid_shape!r}"
            )
        object.__setattr__(self, "fallback_grid_shape", fallback)

    @classmethod
    def paper(cls) -> PipelineOptions:
        """The paper's method alone: :data:`PAPER_OPTIONS`."""
        return PAPER_OPTIONS


#: The paper's method (§3) alone: one grid, the root at the highest voxel is the head (no crown),
#: pruning by length, eq. 4 assigns every label on raw lengths without rejection, eq. 5 over all
#: five end joints, the template's paths along its bones, and a fit whose every bone is drawn to
#: the whole graph with no girdle prior, no chest axis, no hanging elbows and no elbows from stubs.
PAPER_OPTIONS = PipelineOptions(
    fallback_grid_shape=None,
    scoop=scoop.ScoopParams(crown_radius=0.0),
    prune=PruneParams(rise_weight=0.0, cut_weight=0.0),
    match=match.PAPER_OPTIONS,
    template=TemplateParams(paths="bones"),
    chest=ChestParams(enabled=False),
    fit_init=fit_init.InitParams(hang_arm_length=0.0),
    fit=fit.FitParams(girdle_prior_weight=0.0, free_arm_length=0.0, elbow_hold_weight=0.0, branches=False),
    elbows=ElbowParams(tolerance=0.0),
)

#: The methods a config's ``method`` key names.
PRESETS = {"default": PipelineOptions(), "paper": PAPER_OPTIONS}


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


class _Clock:
    """Milliseconds per stage of one frame, from ``start``."""

    def __init__(self, start: float, carved_at: float):
        self.start, self.last = start, carved_at
        self.times = {"carve": 1000 * (carved_at - start)}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.times[stage] = 1000 * (now - self.last)
        self.last = now

    def total(self) -> dict:
        self.times["total"] = 1000 * (time.perf_counter() - self.start)
        return self.times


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
        self.carver = carve.make_carver(rig, options.grid_shape, options.voxel_size, **options.carve.keywords())
        self._fallback_carver: carve.Carver | None = None
        self.descriptors = template_graph.template_descriptors(template, paths=options.template.paths)

    def fallback_carver(self) -> carve.Carver:
        """The carver of ``options.fallback_grid_shape``, built at its first use: most sequences never need it."""
        if self._fallback_carver is None:
            shape = self.options.fallback_grid_shape
            if shape is None:
                raise InputError("PoseEstimator.fallback_carver: options.fallback_grid_shape is None (the rule is off)")
            self._fallback_carver = carve.make_carver(
                self.rig, shape, self.options.voxel_size, **self.options.carve.keywords()
            )
        return self._fallback_carver

    def __call__(self, silhouettes) -> PoseEstimate:
        return self.estimate(silhouettes)

    def estimate(self, silhouettes) -> PoseEstimate:
        """Estimate the pose of one frame from its silhouettes ``(C, H, W)`` (bool or 0/1 uint8)."""
        start = time.perf_counter()
        carved = self._carve(silhouettes, carve.carve_frame(silhouettes, self.carver))
        return self._from_carved(carved, _Clock(start, time.perf_counter()))

    def estimate_batch(self, silhouettes) -> list[PoseEstimate]:
        """Estimate frames ``(F, C, H, W)``: carving batched (vmap), the rest per frame."""
        start = time.perf_counter()
        carved = [
            self._carve(silhouettes[f], result) for f, result in enumerate(carve.carve_batch(silhouettes, self.carver))
        ]
        per_frame_s = (time.perf_counter() - start) / max(1, len(carved))
        results = []
        for frame in carved:
            t0 = time.perf_counter()
            results.append(self._from_carved(frame, _Clock(t0 - per_frame_s, t0)))
        return results

    def skeletal_graph(self, silhouettes) -> GraphEstimate:
        """Carve, scoop and prune one frame ``(C, H, W)`` with this estimator's compiled stages and
        parameters, without matching or fitting (for studies of the graph or of the labelling)."""
        return self._graph(self._carve(silhouettes, carve.carve_frame(silhouettes, self.carver)))

    def _carve(self, silhouettes, carved: carve.CarveResult) -> carve.CarveResult:
        """Carving (§3, §4.1) on the fine grid, then on the fallback grid where that one cut the hull."""
        fallback = None if self.options.fallback_grid_shape is None else self.fallback_carver
        return rules.recarve_if_cut(silhouettes, carved, fallback)

    def _graph(self, carved: carve.CarveResult) -> GraphEstimate:
        """Scooping and pruning (§3.1), then padding for the JAX stages."""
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
        return GraphEstimate(
            carved, scooped, graph, graph.to_padded(padded_size(graph.n_nodes, opts.max_nodes)), status
        )

    def _match(self, staged: GraphEstimate) -> tuple[match.Labels, SkeletalGraph, PaddedGraph]:
        """Labelling (§3.2-3.3), then the head moved to its crown where it was labelled away from the root."""
        pruned, padded = staged.graph, staged.padded
        assert pruned is not None and padded is not None  # the caller stops frames without a graph
        labels = match.label_graph(padded, self.descriptors, self.options.match, root_fill=staged.scooped.root_fill)
        graph = rules.place_head(pruned, labels, staged.carved.grid, self.options.scoop.crown_radius)
        if graph is pruned:
            return labels, graph, padded
        return labels, graph, graph.to_padded(padded.positions.shape[0])

    def _fit(
        self, staged: GraphEstimate, graph: SkeletalGraph, padded: PaddedGraph, labels: match.Labels
    ) -> tuple[np.ndarray, int]:
        """The skeleton fit (§3.3), its shoulders along the chest's axis, then bent elbows from pruned stubs."""
        opts = self.options
        labelled, mask = _labelled(padded, labels)
        shoulder_axis = rules.labels_chest_axis(graph, labels, staged.carved.grid, opts.chest)
        _, result = fit.fit_from_labels(
            padded,
            self.template,
            labelled,
            mask,
            opts.fit,
            left_axis=labels.left_axis.astype(np.float32),
            shoulder_axis=shoulder_axis,
            init_params=opts.fit_init,
        )
        joints, code = jax.device_get((result.joints, result.result))
        joints = np.asarray(joints, dtype=np.float64)
        if opts.elbows.tolerance > 0 and staged.graph is not None:  # off: no need to look for the removed end nodes
            joints = rules.elbows_from_stubs(
                joints, self.template, rules.pruned_ends(staged.scooped.graph, staged.graph), opts.elbows
            )
        return joints, int(code)

    def _from_carved(self, carved: carve.CarveResult, clock: _Clock) -> PoseEstimate:
        """The stages after carving, in order; each frame stops at the first that leaves nothing to go on."""

        def done(status, joints=None, labels=None, graph=None, scoop_status="", fit_result=None):
            return PoseEstimate(
                joints,
                status,
                labels,
                graph,
                carved.grid,
                carved.occupancy,
                CARVE_STATUS[carved.status],
                scoop_status,
                fit_result,
                clock.total(),
            )

        if CARVE_STATUS[carved.status] == "empty":
            return done("empty")
        staged = self._graph(carved)
        clock.lap("scoop")
        status, scoop_status = staged.status, staged.scooped.status
        if staged.graph is None or staged.padded is None:
            return done(status, graph=staged.graph, scoop_status=scoop_status)
        labels, graph, padded = self._match(staged)
        clock.lap("match")
        if labels.status == "invalid_graph" or not (labels.nodes >= 0).any():
            return done(
                labels.status if status == "ok" else status, labels=labels, graph=graph, scoop_status=scoop_status
            )
        status = labels.status if status == "ok" else status
        joints, code = self._fit(staged, graph, padded, labels)
        clock.lap("fit")
        status = "fit_failed" if status == "ok" and code != 0 else status
        return done(status, joints=joints, labels=labels, graph=graph, scoop_status=scoop_status, fit_result=code)


def fit_inputs(
    padded: PaddedGraph,
    labels: match.Labels,
    template: Template,
    shoulder_axis=None,
    init_params: fit_init.InitParams = fit_init.InitParams(),
):
    """What the fit of one frame starts from: the labelled positions (7, 3) (zero where a label is
    missing), the label mask (7,) and the initial joints (15, 3) from the labels (and
    ``shoulder_axis``, :func:`jaxskel.rules.labels_chest_axis`, when given)."""
    labelled, mask = _labelled(padded, labels)
    init = fit_init.init_joints_from_labels(
        labelled,
        template,
        graph=padded,
        label_mask=mask,
        left_axis=labels.left_axis.astype(np.float32),
        shoulder_axis=shoulder_axis,
        init_params=init_params,
    )
    return labelled, mask, init


def _labelled(padded: PaddedGraph, labels: match.Labels):
    mask = labels.nodes >= 0
    return np.where(mask[:, None], labels.positions(padded), 0.0).astype(np.float32), mask


class _LastEstimator:
    """The estimator of the last ``estimate_pose`` call. It holds the rig and template it was built
    for, so the identity test below cannot match a new object at a freed one's address; rigs and
    templates are treated as immutable (their arrays are read-only)."""

    estimator: PoseEstimator | None = None

    @classmethod
    def get(cls, rig: Rig, template: Template, options: PipelineOptions) -> PoseEstimator:
        last = cls.estimator
        if last is None or last.rig is not rig or last.template is not template or last.options != options:
            cls.estimator = None  # free the old one before compiling the new
            last = cls.estimator = PoseEstimator(rig, template, options)
        return last


def estimate_pose(
    silhouettes, rig: Rig, template: Template, options: PipelineOptions = PipelineOptions()
) -> PoseEstimate:
    """One frame, one call: builds the estimator for this rig, template and options, and keeps it
    for the next call with the same objects. For many frames, or several rigs in turn, build a
    :class:`PoseEstimator` and call it."""
    return _LastEstimator.get(rig, template, options)(silhouettes)


def estimate_sequence(
    silhouettes_frames, rig: Rig, template: Template, options: PipelineOptions = PipelineOptions(), batch_size: int = 8
) -> list[PoseEstimate]:
    """Frames ``(F, C, H, W)`` (or an iterable of ``(C, H, W)``) with one compiled estimator."""
    estimator = PoseEstimator(rig, template, options)
    frames = list(silhouettes_frames)
    out = []
    for i in range(0, len(frames), batch_size):
        out += estimator.estimate_batch(np.stack(frames[i : i + batch_size]))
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
