"""The additions to the paper's method, each a named step that the pipeline's options switch off.

The paper (§3) carves one fixed grid, seeds the graph at the highest voxel (the head), labels the
end nodes by eq. 4 and fits the skeleton to the graph. The steps here each repair one way in which
real hulls break those assumptions; :data:`jaxskel.pipeline.PAPER_OPTIONS` turns every one off.

- :func:`recarve_if_cut` (the fallback grid; off: ``PipelineOptions.fallback_grid_shape=None``):
  a frame whose hull the paper's grid cuts is carved again on a larger grid of the same voxels.
- :func:`place_head` (the head's crown; off: ``ScoopParams.crown_radius=0``): a head labelled away
  from the root is moved to the top of the head.
- :func:`labels_chest_axis` (the shoulders' axis; off: ``ChestParams(enabled=False)``): the fit's
  shoulders are initialised along the chest's cross-section rather than the hips' axis.
- :func:`elbows_from_stubs` (bent elbows; off: ``ElbowParams(tolerance=0)``): a fitted elbow is
  turned onto the stub that pruning removed at it.

Other additions are values of the stages' own parameters: the pruning's rise and cut rules
(:class:`jaxskel.pipeline.PruneParams`), the head hypotheses, the root's fill, the rejection and
the scale (:class:`jaxskel.match.MatchOptions`), the template's straight torso paths
(:class:`jaxskel.pipeline.TemplateParams`), the hanging elbows of the initialisation
(:class:`jaxskel.fit_init.InitParams`) and the fit's girdle prior and arm branches
(:class:`jaxskel.fit.FitParams`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
from jaxtyping import Float

from jaxskel import carve, scoop
from jaxskel.errors import InputError
from jaxskel.graph import SkeletalGraph
from jaxskel.grid import GridSpec
from jaxskel.skeleton import JOINT_INDEX, Template

# ------------------------------------------------------------------------------------------------
# The fallback grid

#: The larger grid (1.92 x 1.92 x 2.16 m of the paper's 15 mm voxels) carved for a frame the
#: paper's 1.44 x 1.44 x 1.92 m grid cuts: room for hands raised above the head and arms spread
#: wide. Scooping does not depend on where a grid sits, so a hull that fits both grids gives the
#: same graph on either.
FALLBACK_GRID_SHAPE = (128, 128, 144)


def recarve_if_cut(
    silhouettes, carved: carve.CarveResult, fallback: Callable[[], carve.Carver] | None
) -> carve.CarveResult:
    """``carved`` itself, or the frame carved again by ``fallback()`` (the larger grid's carver)
    when the first grid cut its hull (status ``cut``); ``fallback=None``: the rule is off.

    Why: the paper's grid holds a person standing with the arms down; raised hands or spread arms
    reach past its sides or top, and a cut hull loses the hands, which labelling then cannot find.
    """
    if carved.status != "cut" or fallback is None:
        return carved
    return carve.carve_frame(silhouettes, fallback())


# ------------------------------------------------------------------------------------------------
# The head's crown


def place_head(graph: SkeletalGraph, labels, grid: GridSpec, reach: float) -> SkeletalGraph:
    """The graph with its head node moved to the crown (:func:`jaxskel.scoop.head_crown`, within
    ``reach`` metres: ``ScoopParams.crown_radius``; 0: off) where the head was labelled at an end
    node other than the root; the graph itself otherwise (scooping places the root at its crown).

    Why: a head labelled away from the root (the arms raised above it) is most often a remnant
    that the raised arms' scoops left below the top of the head.
    """
    head = int(labels.nodes[0])
    if head <= 0 or reach <= 0 or graph.voxels.shape[0] == 0:
        return graph
    positions = graph.positions.copy()
    positions[head] = scoop.head_crown(graph, head, grid, reach)
    return dataclasses.replace(graph, positions=positions)


# ------------------------------------------------------------------------------------------------
# The chest's axis for the shoulders


def _finite_at_least(value, low: float, strict: bool = False) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        return False
    return value > low if strict else value >= low


@dataclasses.dataclass(frozen=True)
class ChestParams:
    """The chest's cross-section that gives the fit's shoulders their axis (:func:`chest_axis`).

    Attributes:
        enabled: False: off, the shoulders are initialised along the legs' hinges
            (``Labels.left_axis``) as the hips are.
        slab: (top, bottom) metres below the neck node between which the hull's voxels are the
            chest (usually 0.04-0.10 to 0.15-0.30).
        radius: metres from the neck node in the ground plane within which they are (0.15-0.35).
        min_voxels: fewer voxels than this give no axis.
        min_elongation: a cross-section whose long axis is less than this many times its short one
            (in the variance's terms, >= 1) is nearly round and gives no axis.
    """

    enabled: bool = True
    slab: tuple[float, float] = (0.05, 0.25)
    radius: float = 0.20
    min_voxels: int = 50
    min_elongation: float = 1.5

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise InputError(f"ChestParams.enabled: expected true or false, got {self.enabled!r}")
        slab = tuple(self.slab)
        if len(slab) != 2 or not all(_finite_at_least(v, 0.0) for v in slab) or not slab[0] < slab[1]:
            raise InputError(
                f"ChestParams.slab: expected two distances in metres, 0 <= top < bottom, got {self.slab!r}"
            )
        if not _finite_at_least(self.radius, 0.0, strict=True):
            raise InputError(f"ChestParams.radius: expected a positive number of metres, got {self.radius!r}")
        if isinstance(self.min_voxels, bool) or not isinstance(self.min_voxels, int) or self.min_voxels < 3:
            raise InputError(f"ChestParams.min_voxels: expected an integer >= 3, got {self.min_voxels!r}")
        if not _finite_at_least(self.min_elongation, 1.0):
            raise InputError(f"ChestParams.min_elongation: expected a number >= 1, got {self.min_elongation!r}")
        object.__setattr__(self, "slab", tuple(float(v) for v in slab))
        object.__setattr__(self, "radius", float(self.radius))
        object.__setattr__(self, "min_elongation", float(self.min_elongation))


def chest_axis(
    voxels: Float[np.ndarray, "V 3"], neck: Float[np.ndarray, 3], params: ChestParams = ChestParams()
) -> Float[np.ndarray, 3]:
    """The chest's left-right axis (3,), either sign, z up: the long axis in the ground plane of
    the hull's points ``voxels`` (world metres, e.g. voxel centres) that lie ``params.slab`` metres
    below ``neck`` and within ``params.radius`` of it horizontally; zeros where there are fewer than
    ``params.min_voxels`` of them or their cross-section is nearly round (``params.min_elongation``).

    Why: the fit's shoulders otherwise turn with the torso's axis from the legs' hinges, and the
    upper body turns against the hips (a boxer's guard, a throw) while a stance turns the feet.
    """
    voxels = np.asarray(voxels, np.float64)
    neck = np.asarray(neck, np.float64)
    if voxels.ndim != 2 or voxels.shape[1:] != (3,) or neck.shape != (3,):
        raise InputError(f"chest_axis: expected voxels (V, 3) and neck (3,), got {voxels.shape} and {neck.shape}")
    # per coordinate, 1-D (NumPy's fastest layout for a few thousand points)
    x, y, below = voxels[:, 0] - neck[0], voxels[:, 1] - neck[1], neck[2] - voxels[:, 2]
    radius = params.radius
    near = (below > params.slab[0]) & (below < params.slab[1]) & (x * x + y * y < radius * radius)
    if np.count_nonzero(near) < params.min_voxels:
        return np.zeros(3)
    x, y = x[near], y[near]
    x, y = x - x.mean(), y - y.mean()
    sxx, syy, sxy = x @ x, y @ y, x @ y
    # the 2 x 2 scatter matrix's eigenvalues, and its long axis' angle
    half_gap = np.hypot(0.5 * (sxx - syy), sxy)
    long, short = 0.5 * (sxx + syy) + half_gap, 0.5 * (sxx + syy) - half_gap
    if long < params.min_elongation * short:
        return np.zeros(3)
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    return np.array([np.cos(angle), np.sin(angle), 0.0])


def labels_chest_axis(
    graph: SkeletalGraph, labels, grid: GridSpec, params: ChestParams = ChestParams()
) -> Float[np.ndarray, 3]:
    """:func:`chest_axis` of the graph's voxels below its labelled neck node (float32, the fit's
    ``shoulder_axis``); zeros (no axis) when ``params.enabled`` is False, without a neck label or
    without voxels (e.g. ``SkeletalGraph.from_padded``)."""
    neck = labels.node("Neck")
    if not params.enabled or neck < 0 or graph.voxels.shape[0] == 0:
        return np.zeros(3, np.float32)
    neck = graph.positions[neck]
    # the slab's layers first, on the integer column, before converting voxels to metres
    origin_z, size = float(grid.origin[2]), grid.voxel_size
    z = graph.voxels[:, 2]
    low, high = (neck[2] - params.slab[1] - origin_z) / size - 1.0, (neck[2] - params.slab[0] - origin_z) / size
    layers = graph.voxels[(z >= low) & (z <= high)]
    return chest_axis(grid.index_to_world(layers), neck, params).astype(np.float32)


# ------------------------------------------------------------------------------------------------
# Elbows from pruned stubs


@dataclasses.dataclass(frozen=True)
class ElbowParams:
    """Where a fitted arm's elbow goes when pruning removed an end node at it (:func:`elbows_from_stubs`).

    Attributes:
        tolerance: metres (0: off). A removed end node is the elbow's stub when its distances to
            the fitted shoulder and hand differ from the upper arm's and the forearm's lengths by
            less than this in sum (usually 0.04-0.08).
        side_margin: metres. The stub must lie at least this much closer to its own shoulder than
            to the other one (a stub near the chest's middle is a bump of the chest).
        reach: metres. The elbow goes to the point of the arm's circle of possible elbows nearest
            the stub, which must lie within this distance of it.
    """

    tolerance: float = 0.06
    side_margin: float = 0.15
    reach: float = 0.10

    def __post_init__(self):
        for name in ("tolerance", "side_margin", "reach"):
            value = getattr(self, name)
            if not _finite_at_least(value, 0.0):
                raise InputError(f"ElbowParams.{name}: expected a finite number of metres >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))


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


def _stub_elbow(joints, stubs, upper: float, fore: float, side: str, other: str, params: ElbowParams):
    """The elbow of arm ``side`` placed at its best stub, or None where no stub qualifies."""
    shoulder, hand = joints[JOINT_INDEX[f"Shoulder{side}"]], joints[JOINT_INDEX[f"Hand{side}"]]
    to_shoulder = np.linalg.norm(stubs - shoulder, axis=1)
    to_other = np.linalg.norm(stubs - joints[JOINT_INDEX[f"Shoulder{other}"]], axis=1)
    score = np.abs(to_shoulder - upper) + np.abs(np.linalg.norm(stubs - hand, axis=1) - fore)
    for k in np.argsort(score, kind="stable"):
        if score[k] >= params.tolerance:
            return None
        if to_other[k] - to_shoulder[k] < params.side_margin:
            continue
        elbow = _nearest_elbow(shoulder, hand, upper, fore, stubs[k])
        if elbow is not None and np.linalg.norm(elbow - stubs[k]) < params.reach:
            return elbow
    return None


def elbows_from_stubs(
    joints: Float[np.ndarray, "J 3"],
    template: Template,
    stubs: Float[np.ndarray, "K 3"],
    params: ElbowParams = ElbowParams(),
) -> Float[np.ndarray, "J 3"]:
    """The fitted ``joints`` with each arm's elbow turned about the shoulder-hand axis to the stub
    that pruning removed at it, where there is one (``stubs``: :func:`pruned_ends`).

    Why: a bent arm pressed to the body (a boxing guard, fists at the chest) joins the torso in the
    hull, and its scooped graph leaves the elbow as a short stub beside the hand's. Pruning removes
    the stub (a graph has five end nodes), and the fit, drawn to an arm branch that runs straight
    from the chest to the hand, bends the elbow the wrong way. The stub still marks the elbow: a
    removed end node whose distances to the fitted shoulder and hand match the upper arm's and the
    forearm's lengths, on the arm's own side (see :class:`ElbowParams`). The elbow goes to the point
    of the arm's circle of possible elbows nearest the best such stub, so every bone keeps its length.
    """
    joints = np.array(joints, dtype=np.float64)
    stubs = np.asarray(stubs, dtype=np.float64).reshape(-1, 3)
    if params.tolerance <= 0 or stubs.shape[0] == 0:
        return joints
    rest = template.rest_positions
    for side, other in (("L", "R"), ("R", "L")):
        s, e, h = (JOINT_INDEX[f"{name}{side}"] for name in ("Shoulder", "Elbow", "Hand"))
        upper, fore = float(np.linalg.norm(rest[e] - rest[s])), float(np.linalg.norm(rest[h] - rest[e]))
        elbow = _stub_elbow(joints, stubs, upper, fore, side, other, params)
        if elbow is not None:
            joints[e] = elbow
    return joints
