"""Body mesh: watertight, plausible volume, contains its bone points, convex parts, scaled to the subject."""

import numpy as np
import pytest
import trimesh

from jaxskel import body
from jaxskel.body import PART_NAMES, BodyShape
from jaxskel.errors import InputError

# An adult's body volume (about 1 litre per kg at 60-90 kg).
ADULT_VOLUME_M3 = (0.06, 0.09)
# The thumbs are not modelled (they stick out of the hand's capsule).
NOT_MODELLED = ("lthumb", "rthumb")
# Points that the body reaches with a sphere's surface (tips) rather than enclosing them.
TIPS = ("head", "lfingers", "rfingers", "ltoes", "rtoes")


# ---- a hand-written T-pose in the contract's CMU point format (also used by test_render.py) ----
# An adult 1.72 m tall, standing at the origin facing -y, arms stretched sideways; the subject's
# left is +x. Each name is the position of that CMU bone's tip (metres, z up).

_LEFT = {
    "hipjoint": (0.09, 0.0, 0.93),
    "femur": (0.09, 0.0, 0.50),  # knee
    "tibia": (0.09, 0.0, 0.08),  # ankle
    "foot": (0.09, -0.13, 0.025),  # ball of the foot
    "toes": (0.09, -0.20, 0.02),  # toe tip
    "clavicle": (0.19, 0.0, 1.43),  # shoulder
    "humerus": (0.49, 0.0, 1.43),  # elbow
    "radius": (0.75, 0.0, 1.43),  # wrist
    "wrist": (0.85, 0.0, 1.43),  # knuckles
    "hand": (0.88, 0.0, 1.43),
    "fingers": (0.91, 0.0, 1.43),  # finger tip
    "thumb": (0.80, -0.04, 1.43),
}
_MIDDLE = {
    "root": (0.0, 0.0, 1.00),
    "lowerback": (0.0, 0.0, 1.13),
    "upperback": (0.0, 0.0, 1.27),
    "thorax": (0.0, 0.0, 1.40),  # base of the neck
    "lowerneck": (0.0, 0.0, 1.50),
    "upperneck": (0.0, 0.0, 1.60),  # base of the head
    "head": (0.0, 0.0, 1.72),  # top of the head
}
# CMU's order: root, left leg, right leg, spine and head, left arm, right arm.
_ORDER = (
    ["root"]
    + [f"l{b}" for b in ("hipjoint", "femur", "tibia", "foot", "toes")]
    + [f"r{b}" for b in ("hipjoint", "femur", "tibia", "foot", "toes")]
    + ["lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head"]
    + [f"l{b}" for b in ("clavicle", "humerus", "radius", "wrist", "hand", "fingers", "thumb")]
    + [f"r{b}" for b in ("clavicle", "humerus", "radius", "wrist", "hand", "fingers", "thumb")]
)
STATURE = 1.72


def tpose(offset=(0.0, 0.0, 0.0)):
    """(positions (31, 3), names) of the T-pose, shifted by ``offset``."""
    table = dict(_MIDDLE)
    for bone, (x, y, z) in _LEFT.items():
        table[f"l{bone}"] = (x, y, z)
        table[f"r{bone}"] = (-x, y, z)
    positions = np.array([table[n] for n in _ORDER], dtype=np.float64) + np.asarray(offset, dtype=np.float64)
    return positions, tuple(_ORDER)


def winding_number(mesh, points):
    """Generalised winding number of a closed triangle mesh at ``points`` (1 inside, 0 outside).

    Sum of the signed solid angles of the triangles (Van Oosterom & Strackee); an independent
    inside test (trimesh's needs the rtree package, not installed here).
    """
    a, b, c = (mesh.vertices[mesh.faces[:, k]][None] - points[:, None] for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    dots = (
        la * lb * lc
        + np.einsum("pfi,pfi->pf", a, b) * lc
        + np.einsum("pfi,pfi->pf", a, c) * lb
        + np.einsum("pfi,pfi->pf", b, c) * la
    )
    return np.arctan2(det, dots).sum(axis=1) / (2 * np.pi)


def inside(mesh, points, chunk=200):
    return np.concatenate([winding_number(mesh, points[i : i + chunk]) > 0.5 for i in range(0, len(points), chunk)])


def gap(shape=BodyShape()):
    """How far inside its ideal sphere an icosphere part may fall (metres, for the largest radius)."""
    return body.sphere_gap(shape.sphere_subdivisions) * 0.11


@pytest.fixture(scope="module")
def tpose_mesh():
    positions, names = tpose()
    return body.body_mesh(positions, names)


def test_union_is_watertight_with_adult_volume(tpose_mesh):
    assert tpose_mesh.is_watertight and tpose_mesh.is_winding_consistent
    assert ADULT_VOLUME_M3[0] < tpose_mesh.volume < ADULT_VOLUME_M3[1]
    assert tpose_mesh.bounds[1, 2] == pytest.approx(STATURE, abs=1e-6)  # reaches the top of the head
    assert tpose_mesh.bounds[1, 0] == pytest.approx(0.91, abs=1e-6)  # and the finger tips


def test_parts_are_convex_and_their_union_is_the_body(tpose_mesh):
    positions, names = tpose()
    parts = body.body_parts(positions, names)
    assert len(parts) == len(PART_NAMES)
    for name, part in zip(PART_NAMES, parts):
        assert part.is_watertight and part.is_convex and part.volume > 0, name
        hull = trimesh.convex.convex_hull(part.vertices)
        assert part.volume == pytest.approx(hull.volume, rel=1e-9), name
    # the union is not larger than the sum, and not smaller than the largest part
    volumes = [p.volume for p in parts]
    assert max(volumes) < tpose_mesh.volume < sum(volumes)
    # points inside some part are inside the union, and the others outside it
    rng = np.random.default_rng(0)
    samples = rng.uniform(tpose_mesh.bounds[0], tpose_mesh.bounds[1], size=(1500, 3))
    in_part = [
        np.all(np.einsum("pfi,fi->pf", samples[:, None] - p.triangles[None, :, 0], p.face_normals) < 0, axis=1)
        for p in parts
    ]
    in_parts = np.any(in_part, axis=0)
    assert 0.02 < in_parts.mean() < 0.5
    np.testing.assert_array_equal(in_parts, inside(tpose_mesh, samples))


# The bone each tip ends, to step inwards from the tip along it.
TIP_BASES = {"head": "upperneck", "lfingers": "lhand", "rfingers": "rhand", "ltoes": "lfoot", "rtoes": "rfoot"}


def _check_contains_points(mesh, positions, names, shape=BodyShape()):
    """Every joint is inside the body; every tip is reached to within the icosphere gap."""
    index = {n: i for i, n in enumerate(names)}
    points = []
    for name, point in zip(names, positions):
        if name in NOT_MODELLED:
            continue
        if name in TIPS:
            axis = point - positions[index[TIP_BASES[name]]]
            point = point - gap(shape) * axis / np.linalg.norm(axis)
        points.append(point)
    points = np.array(points)
    assert np.all(inside(mesh, points)), [
        n for n, ok in zip([n for n in names if n not in NOT_MODELLED], inside(mesh, points)) if not ok
    ]


def test_contains_the_bone_points(tpose_mesh):
    positions, names = tpose()
    _check_contains_points(tpose_mesh, positions, names)


def test_reaches_tips_along_the_bones():
    positions, names = tpose()
    index = {n: i for i, n in enumerate(names)}
    parts = dict(zip(PART_NAMES, body.body_parts(positions, names)))
    for part, tip, base in (
        ("hand_l", "lfingers", "lradius"),
        ("foot_r", "rtoes", "rtibia"),
        ("head", "head", "upperneck"),
    ):
        axis = positions[index[tip]] - positions[index[base]]
        axis /= np.linalg.norm(axis)
        reach = (parts[part].vertices - positions[index[base]]) @ axis
        length = (positions[index[tip]] - positions[index[base]]) @ axis
        assert length - gap() <= reach.max() <= length + 1e-9, part


def test_radii_scale_with_the_subject():
    positions, names = tpose()
    scale = 1.1
    big = positions * scale  # the same person 10 % larger in every direction
    assert body.subject_scale(big, names) == pytest.approx(scale * body.subject_scale(positions, names), rel=1e-8)
    small_parts, big_parts = body.body_parts(positions, names), body.body_parts(big, names)
    for name, a, b in zip(PART_NAMES, small_parts, big_parts):
        assert b.volume == pytest.approx(scale**3 * a.volume, rel=1e-6), name
    fixed = BodyShape(scale_to_subject=False)
    spheres = body.part_spheres(positions, names, fixed)
    assert spheres["head"][1][0] == fixed.head_radius
    assert spheres["thigh_l"][1].tolist() == [fixed.thigh_radius, fixed.knee_radius]
    thin = body.body_mesh(positions, names, BodyShape(thigh_radius=0.06, knee_radius=0.04))
    assert thin.volume < body.body_mesh(positions, names).volume


def test_pose_invariant_scale_and_translation():
    positions, names = tpose()
    moved = positions + [1.0, -0.5, 0.0]
    assert body.subject_scale(moved, names) == body.subject_scale(positions, names)
    a, b = body.body_polytopes(positions, names), body.body_polytopes(moved, names)
    for pa, pb in zip(a, b):
        np.testing.assert_allclose(pb.vertices, pa.vertices + [1.0, -0.5, 0.0], atol=1e-9)


def test_polytope_planes_match_faces():
    positions, names = tpose([0.3, 0.2, 0.0])
    for part in body.body_polytopes(positions, names):
        a, b, c = (part.vertices[part.faces[:, k]] for k in range(3))
        normal = np.cross(b - a, c - a)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        np.testing.assert_allclose(normal, part.planes[:, :3], atol=1e-6)
        np.testing.assert_allclose(np.einsum("ij,ij->i", a, part.planes[:, :3]) + part.planes[:, 3], 0, atol=1e-9)
        # every vertex is inside every face plane (convex)
        assert np.all(part.vertices @ part.planes[:, :3].T + part.planes[:, 3] <= 1e-9)
        # neighbours share the edge opposite each corner
        for k in range(3):
            edge = np.sort(part.faces[:, [(k + 1) % 3, (k + 2) % 3]], axis=1)
            other = part.faces[part.neighbors[:, k]]
            assert np.all((other == edge[:, :1]).any(axis=1) & (other == edge[:, 1:]).any(axis=1))


def test_bad_input_is_reported():
    positions, names = tpose()
    with pytest.raises(InputError, match="lfemur"):
        keep = [i for i, n in enumerate(names) if n != "lfemur"]
        body.body_mesh(positions[keep], [names[i] for i in keep])
    bad = positions.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="finite"):
        body.body_parts(bad, names)
    with pytest.raises(InputError, match="one name per point"):
        body.body_parts(positions, names[:-1])
    with pytest.raises(InputError, match="head_radius"):
        BodyShape(head_radius=-0.1)
    with pytest.raises(InputError, match="sphere_subdivisions"):
        BodyShape(sphere_subdivisions=9)


def test_optional_points_fall_back():
    positions, names = tpose()
    keep = [i for i, n in enumerate(names) if n not in ("ltoes", "rtoes", "lhand", "lfingers", "lowerneck")]
    mesh = body.body_mesh(positions[keep], [names[i] for i in keep])
    assert mesh.is_watertight and ADULT_VOLUME_M3[0] < mesh.volume < ADULT_VOLUME_M3[1]


def test_real_cmu_frame(cmu_dir):
    from jaxskel import mocap

    skeleton, motion = mocap.load_cmu_trial(cmu_dir, "13_18")
    positions, names = mocap.forward_kinematics(skeleton, motion.select(slice(0, 1)))
    mesh = body.body_mesh(positions[0], names)
    assert mesh.is_watertight
    assert ADULT_VOLUME_M3[0] < mesh.volume < ADULT_VOLUME_M3[1]
    _check_contains_points(mesh, positions[0], names)
