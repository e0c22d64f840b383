"""A subject's body as a watertight mesh, posed by one frame of motion capture.

The body is a union of convex parts, each the convex hull of a few spheres placed on the subject's
own bone points (the contract's CMU point format: ``names`` holds ``"root"`` and one entry per ASF
bone, the position of that bone's tip):

========== ===============================================================================
part       spheres (point names of the left side; the right side mirrors them)
========== ===============================================================================
head       one reaching the top of the head (``head``) along the head bone, one at its base
           (``upperneck``)
neck       the upper neck bone (``lowerneck`` to ``upperneck``); the torso's sphere at the base
           of the neck (``thorax``) covers the lower one
torso      a flat hull of the hip joints (``lhipjoint``/``rhipjoint``), two spheres either
           side of the waist (``lowerback``) and of the chest (``upperback``), the base of the
           neck (``thorax``) and the shoulders (``lclavicle``/``rclavicle``)
upper arm  shoulder (``lclavicle``) to elbow (``lhumerus``)
forearm    elbow to wrist (``lradius``)
hand       wrist, knuckles (``lwrist``) and one reaching the finger tip (``lfingers``)
thigh      hip joint (``lhipjoint``) to knee (``lfemur``)
shin       knee to ankle (``ltibia``)
foot       ankle, ball of the foot (``lfoot``) and one reaching the toe tip (``ltoes``)
========== ===============================================================================

Spheres are icospheres (vertices on the sphere), so each part is a convex polyhedron slightly
inside its ideal capsule-like shape: by at most :func:`sphere_gap` times the radius (1.8 % at the
default subdivision, under 2 mm for the head). The radii of :class:`BodyShape` are those of a reference adult; they scale
with the subject's length chain (thigh + shin + spine + neck + head bone), which is pose-invariant.
:func:`body_mesh` is the boolean union of the parts (manifold3d, double precision), watertight. The renderer uses
the convex parts directly (a ray hits the union exactly when it hits one part).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from jaxtyping import Float
from scipy.spatial import ConvexHull

from jaxskel.errors import InputError, describe_array

# Parts in the order body_parts returns them.
PART_NAMES: tuple[str, ...] = (
    "head",
    "neck",
    "torso",
    "upperarm_l",
    "forearm_l",
    "hand_l",
    "upperarm_r",
    "forearm_r",
    "hand_r",
    "thigh_l",
    "shin_l",
    "foot_l",
    "thigh_r",
    "shin_r",
    "foot_r",
)

# Point names every frame must have; the optional ones below have fallbacks.
REQUIRED_POINTS: tuple[str, ...] = (
    "root",
    "lhipjoint",
    "rhipjoint",
    "lfemur",
    "rfemur",
    "ltibia",
    "rtibia",
    "lfoot",
    "rfoot",
    "lowerback",
    "upperback",
    "thorax",
    "head",
    "lclavicle",
    "rclavicle",
    "lhumerus",
    "rhumerus",
    "lradius",
    "rradius",
)
# Where an optional point is missing, the first present name of its list stands in.
_FALLBACKS = {
    "upperneck": ("upperneck", "lowerneck", "thorax"),
    "lowerneck": ("lowerneck", "thorax"),
    "lfingers": ("lfingers", "lhand", "lwrist"),
    "rfingers": ("rfingers", "rhand", "rwrist"),
    "lwrist": ("lwrist", "lhand", "lfingers"),
    "rwrist": ("rwrist", "rhand", "rfingers"),
    "ltoes": ("ltoes", "lfoot"),
    "rtoes": ("rtoes", "rfoot"),
}


@dataclasses.dataclass(frozen=True)
class BodyShape:
    """Radii (metres, for the reference adult) of the body's spheres, and how they scale.

    With ``scale_to_subject`` (default) every radius and half-width is multiplied by
    ``chain / reference_chain``, where ``chain`` is the sum of the subject's bone lengths mean
    femur + mean tibia + lowerback + upperback + thorax + lowerneck + upperneck + head, measured
    on the given frame (bone lengths do not change with the pose).
    ``reference_chain`` = 1.55 m is the chain of an adult about 1.70 m tall (CMU subject 13 has
    1.53 m); the defaults give such an adult about 0.07 m^3. ``sphere_subdivisions`` is the
    icosphere level of every sphere (2: 162 vertices; 1: 42; 3: 642).
    """

    reference_chain: float = 1.55
    scale_to_subject: bool = True
    head_radius: float = 0.100  # reaches the top of the head
    jaw_radius: float = 0.070  # at the base of the head bone
    neck_radius: float = 0.055
    neck_base_radius: float = 0.075  # torso sphere at the base of the neck
    hip_radius: float = 0.100  # torso spheres at the hip joints
    waist_radius: float = 0.095
    waist_half_width: float = 0.070  # lateral offset of the two waist spheres
    chest_radius: float = 0.105
    chest_half_width: float = 0.075
    shoulder_radius: float = 0.055
    elbow_radius: float = 0.042
    wrist_radius: float = 0.030
    knuckle_radius: float = 0.028
    fingertip_radius: float = 0.018  # reaches the finger tip
    thigh_radius: float = 0.085  # at the hip joint
    knee_radius: float = 0.055
    ankle_radius: float = 0.040
    ball_radius: float = 0.032
    toe_radius: float = 0.022  # reaches the toe tip
    sphere_subdivisions: int = 2

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name == "scale_to_subject":
                if not isinstance(value, bool):
                    raise InputError(f"BodyShape.scale_to_subject: expected a bool, got {value!r}")
            elif field.name == "sphere_subdivisions":
                if not isinstance(value, int) or not 0 <= value <= 4:
                    raise InputError(f"BodyShape.sphere_subdivisions: expected an integer in 0..4, got {value!r}")
            elif not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise InputError(f"BodyShape.{field.name}: expected a positive number of metres, got {value!r}")


@functools.lru_cache(maxsize=8)
def unit_sphere(subdivisions: int) -> np.ndarray:
    """Vertices (V, 3) of the unit icosphere (read-only)."""
    import trimesh

    vertices = np.array(trimesh.creation.icosphere(subdivisions=subdivisions).vertices, dtype=np.float64)
    vertices /= np.linalg.norm(vertices, axis=1, keepdims=True)
    vertices.setflags(write=False)
    return vertices


@functools.lru_cache(maxsize=8)
def sphere_gap(subdivisions: int) -> float:
    """Largest shortfall, as a fraction of the radius, of an icosphere's hull from its sphere (1 - inradius)."""
    hull = ConvexHull(unit_sphere(subdivisions))
    return float(1.0 + hull.equations[:, 3].max())


def _point_table(positions, names) -> dict[str, np.ndarray]:
    positions = np.asarray(positions)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise InputError(f"positions: expected one frame of points (P, 3), got {describe_array(positions)}")
    if not np.issubdtype(positions.dtype, np.floating) or not np.all(np.isfinite(positions)):
        raise InputError(
            f"positions: expected finite floats in metres, got {describe_array(positions)} with non-finite values"
        )
    names = tuple(names)
    if len(names) != len(positions):
        raise InputError(f"names: expected one name per point ({len(positions)}), got {len(names)}")
    if len(set(names)) != len(names):
        raise InputError(
            f"names: expected unique names, got duplicates {sorted({n for n in names if names.count(n) > 1})}"
        )
    table = dict(zip(names, positions.astype(np.float64)))
    missing = [n for n in REQUIRED_POINTS if n not in table]
    if missing:
        raise InputError(
            f"names: expected the CMU bone points {list(REQUIRED_POINTS)}, missing {missing} (got {list(names)})"
        )
    for wanted, options in _FALLBACKS.items():
        present = [o for o in options if o in table]
        if not present:
            raise InputError(f"names: expected one of {list(options)}, got none (got {list(names)})")
        table.setdefault(wanted, table[present[0]])
    return table


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    norm = np.linalg.norm(v)
    if not norm > 1e-9:
        raise InputError(f"positions: expected distinct points for the {what}, got them coinciding")
    return v / norm


def subject_scale(positions: Float[np.ndarray, "P 3"], names: Sequence[str], shape: BodyShape = BodyShape()) -> float:
    """The factor :class:`BodyShape` radii are multiplied by for this subject (1 without scaling)."""
    p = _point_table(positions, names)
    return _scale(p, shape)


def _scale(p, shape) -> float:
    if not shape.scale_to_subject:
        return 1.0
    d = lambda a, b: float(np.linalg.norm(p[a] - p[b]))  # noqa: E731
    chain = (
        (d("lfemur", "lhipjoint") + d("rfemur", "rhipjoint")) / 2
        + (d("ltibia", "lfemur") + d("rtibia", "rfemur")) / 2
        + d("lowerback", "root")
        + d("upperback", "lowerback")
        + d("thorax", "upperback")
        + d("lowerneck", "thorax")
        + d("upperneck", "lowerneck")
        + d("head", "upperneck")
    )
    # Rounded so that every frame of a subject gets bit-identical radii (the capsule cache below
    # relies on it); 1e-9 is far below any geometric tolerance.
    return round(chain / shape.reference_chain, 9)


def part_spheres(
    positions: Float[np.ndarray, "P 3"], names: Sequence[str], shape: BodyShape = BodyShape()
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Sphere centres (k, 3) and radii (k,) of every part (:data:`PART_NAMES` order), in metres."""
    p = _point_table(positions, names)
    s = _scale(p, shape)

    def reaching(tip, base, radius):
        """Centre of a sphere of ``radius`` whose surface reaches ``tip`` along the bone from ``base``."""
        return p[tip] - radius * _unit(p[tip] - p[base], f"bone {base} -> {tip}")

    parts: dict[str, tuple[list, list]] = {}
    r_head = shape.head_radius * s
    parts["head"] = ([reaching("head", "upperneck", r_head), p["upperneck"]], [r_head, shape.jaw_radius * s])
    # One bone (lowerneck tip to upperneck tip) keeps the neck rigid; the torso's sphere at the
    # base of the neck covers the bone below it.
    parts["neck"] = ([p["lowerneck"], p["upperneck"]], [shape.neck_radius * s] * 2)

    up = _unit(p["thorax"] - p["root"], "spine root -> thorax")

    def lateral(left, right):  # noqa: E306
        v = p[left] - p[right]
        return _unit(v - (v @ up) * up, f"left-right axis {right} -> {left}")

    hips_lat, shoulders_lat = lateral("lhipjoint", "rhipjoint"), lateral("lclavicle", "rclavicle")
    waist_w, chest_w = shape.waist_half_width * s, shape.chest_half_width * s
    parts["torso"] = (
        [
            p["lhipjoint"],
            p["rhipjoint"],
            p["lowerback"] + waist_w * hips_lat,
            p["lowerback"] - waist_w * hips_lat,
            p["upperback"] + chest_w * shoulders_lat,
            p["upperback"] - chest_w * shoulders_lat,
            p["thorax"],
            p["lclavicle"],
            p["rclavicle"],
        ],
        [shape.hip_radius * s] * 2
        + [shape.waist_radius * s] * 2
        + [shape.chest_radius * s] * 2
        + [shape.neck_base_radius * s]
        + [shape.shoulder_radius * s] * 2,
    )
    for side in "lr":
        sh, el, wr = p[f"{side}clavicle"], p[f"{side}humerus"], p[f"{side}radius"]
        parts[f"upperarm_{side}"] = ([sh, el], [shape.shoulder_radius * s, shape.elbow_radius * s])
        parts[f"forearm_{side}"] = ([el, wr], [shape.elbow_radius * s, shape.wrist_radius * s])
        r_tip = shape.fingertip_radius * s
        parts[f"hand_{side}"] = (
            [wr, p[f"{side}wrist"], reaching(f"{side}fingers", f"{side}radius", r_tip)],
            [shape.wrist_radius * s, shape.knuckle_radius * s, r_tip],
        )
    for side in "lr":
        hip, knee, ankle = p[f"{side}hipjoint"], p[f"{side}femur"], p[f"{side}tibia"]
        parts[f"thigh_{side}"] = ([hip, knee], [shape.thigh_radius * s, shape.knee_radius * s])
        parts[f"shin_{side}"] = ([knee, ankle], [shape.knee_radius * s, shape.ankle_radius * s])
        r_toe = shape.toe_radius * s
        parts[f"foot_{side}"] = (
            [ankle, p[f"{side}foot"], reaching(f"{side}toes", f"{side}tibia", r_toe)],
            [shape.ankle_radius * s, shape.ball_radius * s, r_toe],
        )
    return {
        name: (np.array(parts[name][0], dtype=np.float64), np.array(parts[name][1], dtype=np.float64))
        for name in PART_NAMES
    }


def sphere_points(
    centres: Float[np.ndarray, "K 3"], radii: Float[np.ndarray, K], subdivisions: int = 2
) -> Float[np.ndarray, "N 3"]:
    """The icosphere vertices of all spheres (world-aligned icospheres), stacked."""
    return (centres[:, None, :] + radii[:, None, None] * unit_sphere(subdivisions)[None]).reshape(-1, 3)


class Polytope(NamedTuple):
    """A convex polyhedron: ``vertices`` (n, 3) metres; ``faces`` (m, 3) vertex indices, wound
    counter-clockwise seen from outside; ``neighbors`` (m, 3) the face across the edge opposite
    each corner; ``planes`` (m, 4) with ``n . x + d <= 0`` inside (``n`` the outward unit normal)."""

    vertices: np.ndarray
    faces: np.ndarray
    neighbors: np.ndarray
    planes: np.ndarray


def polytope(points: Float[np.ndarray, "N 3"]) -> Polytope:
    """The convex hull of ``points`` (SciPy's Qhull, default options), keeping only its vertices."""
    hull = ConvexHull(points)
    a, b, c = (hull.points[hull.simplices[:, k]] for k in range(3))
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), hull.equations[:, :3]) < 0
    faces, neighbors = hull.simplices.copy(), hull.neighbors.copy()
    faces[flip, 1], faces[flip, 2] = hull.simplices[flip, 2], hull.simplices[flip, 1]
    neighbors[flip, 1], neighbors[flip, 2] = hull.neighbors[flip, 2], hull.neighbors[flip, 1]
    used, inverse = np.unique(faces, return_inverse=True)
    return Polytope(hull.points[used], inverse.reshape(-1, 3), neighbors, hull.equations.copy())


def _align_z(direction: np.ndarray) -> np.ndarray:
    """The rotation taking +z to unit ``direction`` (the smallest one; 180 degrees about x for -z)."""
    c = float(direction[2])
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.array([-direction[1], direction[0], 0.0])  # z x direction
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _capsule_frame(centres: np.ndarray) -> tuple[np.ndarray, float]:
    """(Rotation, length) placing a two-sphere part: first sphere at the origin, second on +z.

    The length is rounded to 1e-9 m, so the second centre moves by at most 5e-10 m; it makes the
    part a rigid copy of a cached canonical hull in every frame (bone lengths are constant).
    """
    axis = centres[1] - centres[0]
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        return np.eye(3), 0.0
    return _align_z(axis / length), round(length, 9)


def _canonical_points(radii: tuple[float, float], length: float, subdivisions: int) -> np.ndarray:
    sphere = unit_sphere(subdivisions)
    return np.concatenate([radii[0] * sphere, radii[1] * sphere + [0.0, 0.0, length]])


@functools.lru_cache(maxsize=1024)
def _canonical_capsule(radii: tuple[float, float], length: float, subdivisions: int) -> Polytope:
    return polytope(_canonical_points(radii, length, subdivisions))


def _part_points(centres, radii, subdivisions) -> np.ndarray:
    if len(radii) == 2:  # capsule-like parts use icospheres aligned with their bone
        rotation, length = _capsule_frame(centres)
        return _canonical_points((float(radii[0]), float(radii[1])), length, subdivisions) @ rotation.T + centres[0]
    return sphere_points(centres, radii, subdivisions)


def body_part_points(
    positions: Float[np.ndarray, "P 3"], names: Sequence[str], shape: BodyShape = BodyShape()
) -> dict[str, np.ndarray]:
    """For each part (:data:`PART_NAMES` order), the points (n, 3) whose convex hull it is.

    Two-sphere parts use icospheres rotated with their bone (the smallest rotation taking +z to
    the bone), the others world-aligned icospheres.
    """
    spheres = part_spheres(positions, names, shape)
    return {name: _part_points(c, r, shape.sphere_subdivisions) for name, (c, r) in spheres.items()}


def body_polytopes(
    positions: Float[np.ndarray, "P 3"], names: Sequence[str], shape: BodyShape = BodyShape()
) -> list[Polytope]:
    """The convex parts (:data:`PART_NAMES` order) as :class:`Polytope` s, the hulls of :func:`body_part_points`.

    Two-sphere parts are rigid copies of a cached hull (computed once per subject and radii), the
    others are hulled per frame: this is the fast path the renderer takes.
    """
    result = []
    for centres, radii in part_spheres(positions, names, shape).values():
        if len(radii) == 2:
            rotation, length = _capsule_frame(centres)
            canonical = _canonical_capsule((float(radii[0]), float(radii[1])), length, shape.sphere_subdivisions)
            normals = canonical.planes[:, :3] @ rotation.T
            offsets = canonical.planes[:, 3] - normals @ centres[0]
            result.append(
                Polytope(
                    canonical.vertices @ rotation.T + centres[0],
                    canonical.faces,
                    canonical.neighbors,
                    np.concatenate([normals, offsets[:, None]], axis=1),
                )
            )
        else:
            result.append(polytope(sphere_points(centres, radii, shape.sphere_subdivisions)))
    return result


def polytope_mesh(part: Polytope):
    """A :class:`Polytope` as a watertight, convex ``trimesh.Trimesh``."""
    import trimesh

    return trimesh.Trimesh(vertices=part.vertices, faces=part.faces, process=False)


def body_parts(positions: Float[np.ndarray, "P 3"], names: Sequence[str], shape: BodyShape = BodyShape()) -> list:
    """The convex parts of the body (``trimesh.Trimesh`` each, :data:`PART_NAMES` order)."""
    return [polytope_mesh(part) for part in body_polytopes(positions, names, shape)]


def union_mesh(parts: Sequence[Polytope]):
    """The boolean union of closed convex parts, in double precision (manifold3d), as a ``trimesh.Trimesh``.

    manifold3d's ``Mesh64`` keeps float64 vertices (trimesh's own manifold engine rounds to float32,
    which leaves zero-area slivers).
    """
    import manifold3d
    import trimesh

    solids = [
        manifold3d.Manifold(
            manifold3d.Mesh64(
                vert_properties=np.ascontiguousarray(part.vertices, dtype=np.float64),
                tri_verts=np.ascontiguousarray(part.faces, dtype=np.uint64),
            )
        )
        for part in parts
    ]
    union = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add).to_mesh64()
    return trimesh.Trimesh(
        vertices=np.asarray(union.vert_properties)[:, :3],
        faces=np.asarray(union.tri_verts, dtype=np.int64),
        process=False,
    )


def body_mesh(positions: Float[np.ndarray, "P 3"], names: Sequence[str], shape: BodyShape = BodyShape()):
    """The whole body: the boolean union of :func:`body_parts`, a watertight ``trimesh.Trimesh`` (metres)."""
    mesh = union_mesh(body_polytopes(positions, names, shape))
    if not mesh.is_watertight:  # manifold3d's union of closed solids is closed; keep the promise checked
        raise InputError("body_mesh: the union of the parts is not watertight (degenerate pose?)")
    return mesh
