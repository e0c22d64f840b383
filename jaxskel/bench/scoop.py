"""Speed of the skeletal-graph stage: jaxskel's voxel scooping against kimimaro (TEASAR) and
scikit-image's ``skeletonize`` (Lee), in the same process, on the same body-sized volumes.

Volumes (``--source``): ``synthetic`` voxel bodies (``synthetic_body``: ellipsoid head, torso and
pelvis, capsule limbs, in a T pose, a walking pose and a pose with a hand on the hip; the tests use
the same generator) on the paper's grid (96 x 96 x 128 voxels of 15 mm), 20-40k occupied voxels
each; or ``cmu``, carved hulls of CMU frames (:func:`cmu_hulls`, needs the data).

    jaxskel bench --stages scoop    (or python -m jaxskel.bench.scoop [--quick] [--source synthetic|cmu] [--out FILE])

``run(quick)`` returns ``{"jaxskel_ms", "kimimaro_ms", "skimage_ms", "n_voxels", ...}``: medians in ms
per frame over all volumes and repetitions. ``jaxskel_ms`` is ``scoop_skeleton`` plus ``prune_graph``
(what a pipeline frame pays); ``jaxskel_scoop_ms`` the scooping alone. Peers are imported lazily.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from jaxskel.grid import GridSpec

# ----------------------------------------------------------------------------- synthetic bodies
POSES = ("t", "walk", "loop")


def _rotation_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _Painter:
    """Adds solids, given in a body frame (x right-left, y forward, z up, metres), to an occupancy
    grid; the body frame is turned by ``yaw`` about the vertical axis through the grid's xy centre."""

    def __init__(self, grid: GridSpec, yaw: float, thicken: float):
        self.grid = grid
        self.rot = _rotation_z(yaw)
        ex, ey, _ = grid.extent
        self.center = np.array([grid.origin[0] + ex / 2, grid.origin[1] + ey / 2, 0.0])
        self.thicken = thicken
        self.occ = np.zeros(grid.shape, bool)

    def world(self, p) -> np.ndarray:
        return self.center + self.rot @ np.asarray(p, float)

    def _box(self, lo, hi):
        """Voxel-centre coordinates (body frame) of the grid box covering world AABB [lo, hi]."""
        g = self.grid
        i0 = np.maximum(g.world_to_index(lo), 0)
        i1 = np.minimum(g.world_to_index(hi) + 1, np.asarray(g.shape))
        if np.any(i1 <= i0):
            return None, None
        sl = tuple(slice(a, b) for a, b in zip(i0, i1, strict=True))
        axes = [g.origin[a] + (np.arange(i0[a], i1[a]) + 0.5) * g.voxel_size for a in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        return sl, (pts - self.center) @ self.rot  # world -> body frame

    def capsule(self, a, b, ra, rb=None):
        """A cone-capsule from a to b, radius ra at a and rb at b (body frame, metres)."""
        rb = ra if rb is None else rb
        ra, rb = ra + self.thicken, rb + self.thicken
        wa, wb = self.world(a), self.world(b)
        r = max(ra, rb)
        sl, p = self._box(np.minimum(wa, wb) - r, np.maximum(wa, wb) + r)
        if sl is None:
            return
        a, b = np.asarray(a, float), np.asarray(b, float)
        ab = b - a
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
        self.occ[sl] |= d <= ra + (rb - ra) * t

    def ellipsoid(self, c, radii):
        radii = np.asarray(radii, float) + self.thicken
        wc = self.world(c)
        r = radii.max()
        sl, p = self._box(wc - r, wc + r)
        if sl is None:
            return
        self.occ[sl] |= (((p - np.asarray(c, float)) / radii) ** 2).sum(-1) <= 1.0

    def elliptic_cylinder(self, cx, cy, rx, ry, z0, z1):
        rx, ry = rx + self.thicken, ry + self.thicken
        wc0, wc1 = self.world((cx, cy, z0)), self.world((cx, cy, z1))
        r = max(rx, ry)
        sl, p = self._box(np.minimum(wc0, wc1) - np.array([r, r, 0]), np.maximum(wc0, wc1) + np.array([r, r, 0]))
        if sl is None:
            return
        inside = ((p[..., 0] - cx) / rx) ** 2 + ((p[..., 1] - cy) / ry) ** 2 <= 1.0
        self.occ[sl] |= inside & (p[..., 2] >= z0) & (p[..., 2] <= z1)


def synthetic_body(
    pose: str = "t", grid: GridSpec | None = None, yaw: float = np.pi / 4, thicken: float = 0.01
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A voxel body standing on the floor at the grid's xy centre, about 1.75 m tall.

    Args:
        pose: ``"t"`` (arms straight out sideways), ``"walk"`` (legs in stride, arms swinging at the
            sides, clear of the torso) or ``"loop"`` (left arm out, right hand resting on the hip,
            which closes a loop through the hull).
        grid: the grid (default: the paper's 96 x 96 x 128 of 15 mm, floor at z = 0).
        yaw: rotation of the body about the vertical (radians); the default 45 degrees lays the T
            pose's 1.7 m arm span along the grid's diagonal so that it fits the 1.44 m wide grid.
        thicken: metres added to every radius (a visual hull is fatter than the body).

    Returns:
        ``(occupancy (X, Y, Z) bool, landmarks)`` where landmarks maps ``"Head"`` (top of the head),
        ``"HandL"``, ``"HandR"``, ``"FootL"``, ``"FootR"`` (the far tips of hands and feet) to world
        positions, and ``"loop"`` poses leave out ``"HandR"`` (that hand is not an extremity there).
    """
    if pose not in POSES:
        raise ValueError(f"synthetic_body: pose must be one of {POSES}, got {pose!r}")
    grid = GridSpec() if grid is None else grid
    pa = _Painter(grid, yaw, thicken)
    head_top = (0.0, 0.0, 1.73)
    pa.ellipsoid((0.0, 0.0, 1.615), (0.09, 0.10, 0.115))
    pa.capsule((0.0, 0.0, 1.40), (0.0, 0.0, 1.55), 0.055)
    pa.elliptic_cylinder(0.0, 0.0, 0.17, 0.11, 0.90, 1.40)
    pa.capsule((-0.13, 0.0, 1.38), (0.13, 0.0, 1.38), 0.07)  # shoulders
    pa.ellipsoid((0.0, 0.0, 0.93), (0.165, 0.115, 0.11))  # pelvis
    tips: dict[str, tuple] = {"Head": head_top}

    def arm(side, elbow, wrist, hand, name):
        shoulder = (side * 0.17, 0.0, 1.39)
        pa.capsule(shoulder, elbow, 0.05, 0.042)
        pa.capsule(elbow, wrist, 0.042, 0.035)
        pa.capsule(wrist, hand, 0.04, 0.04)
        d = np.asarray(hand, float) - np.asarray(wrist, float)
        tips[name] = tuple(np.asarray(hand) + d / np.linalg.norm(d) * (0.04 + thicken))

    def leg(side, knee, ankle, toe, name):
        hip = (side * 0.09, 0.0, 0.90)
        pa.capsule(hip, knee, 0.08, 0.055)
        pa.capsule(knee, ankle, 0.055, 0.045)
        pa.capsule(ankle, toe, 0.045, 0.035)
        d = np.asarray(toe, float) - np.asarray(ankle, float)
        tips[name] = tuple(np.asarray(toe) + d / np.linalg.norm(d) * (0.035 + thicken))

    # the subject's left is +x in the body frame
    if pose == "t":
        for side, name in ((1, "HandL"), (-1, "HandR")):
            arm(side, (side * 0.45, 0.0, 1.39), (side * 0.70, 0.0, 1.39), (side * 0.78, 0.0, 1.39), name)
        for side, name in ((1, "FootL"), (-1, "FootR")):
            leg(side, (side * 0.10, 0.0, 0.50), (side * 0.11, -0.02, 0.09), (side * 0.11, 0.15, 0.05), name)
    elif pose == "walk":
        arm(1, (0.29, 0.10, 1.13), (0.31, 0.24, 0.92), (0.31, 0.29, 0.84), "HandL")
        arm(-1, (-0.29, -0.10, 1.13), (-0.31, -0.22, 0.91), (-0.31, -0.25, 0.83), "HandR")
        leg(1, (0.10, 0.17, 0.52), (0.10, 0.20, 0.10), (0.10, 0.36, 0.05), "FootL")
        leg(-1, (-0.10, -0.10, 0.50), (-0.10, -0.30, 0.14), (-0.10, -0.42, 0.06), "FootR")
    else:  # loop: right hand on the right hip
        arm(1, (0.45, 0.0, 1.39), (0.70, 0.0, 1.39), (0.78, 0.0, 1.39), "HandL")
        shoulder = (-0.17, 0.0, 1.39)
        pa.capsule(shoulder, (-0.42, 0.0, 1.16), 0.05, 0.042)
        pa.capsule((-0.42, 0.0, 1.16), (-0.21, 0.0, 0.96), 0.042, 0.038)
        for side, name in ((1, "FootL"), (-1, "FootR")):
            leg(side, (side * 0.10, 0.0, 0.50), (side * 0.11, -0.02, 0.09), (side * 0.11, 0.15, 0.05), name)
    landmarks = {k: pa.world(v) for k, v in tips.items()}
    return pa.occ, landmarks


# The benchmark's volumes: (pose, yaw in degrees).
VOLUMES = (("t", 45.0), ("walk", 0.0), ("walk", 60.0), ("loop", 45.0))


def cmu_hulls(n_per_sequence: int = 1, sequences=None):
    """Carved hulls of CMU frames: exact silhouettes of jaxskel's body from the default 10-camera ring,
    carved (:func:`jaxskel.carve.carve_hull`) on the paper's grid centred under the subject (benchmark
    input only: the grid is placed from the mocap root). Needs the CMU data (``JAXSKEL_DATA``).
    Returns ``[(name, occupancy, grid)]``."""
    from jaxskel import datasets, mocap

    out = []
    for seq in sequences or datasets.TABLE1_SEQUENCES:
        skel, motion = mocap.load_cmu_trial(datasets.cmu_dir(), seq)
        positions, names = mocap.forward_kinematics(skel, motion)
        for f in np.linspace(0, len(positions) - 1, n_per_sequence).astype(int):
            out.append((f"{seq}@{f}", *carved_frame(positions[f], names)))
    return out


def carved_frame(points, names):
    """One mocap frame's hull as the benchmarks carve it: exact silhouettes from the default
    10-camera ring centred on the root, carved by :func:`jaxskel.carve.carve_hull` on the paper's
    grid centred under the root. Returns ``(occupancy, grid)`` (NumPy)."""
    from jaxskel import camera, carve, render

    root = points[0, :2]
    rig = camera.ring_rig(center_xy=tuple(root), target=(float(root[0]), float(root[1]), camera.RING_TARGET[2]))
    grid = GridSpec().centered_at(root, 0.0)
    return np.asarray(carve.carve_hull(render.render_silhouettes(rig, points, names), rig, grid)), grid


# ----------------------------------------------------------------------------- timing
def _median_ms(fn, arg, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(arg)
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def run(quick: bool = False, source: str = "synthetic") -> dict:
    """Time jaxskel, kimimaro and scikit-image on the same volumes; medians in ms per frame.

    ``source``: ``"synthetic"`` (the four ``VOLUMES``) or ``"cmu"`` (carved hulls of one frame of
    every Table 1 sequence, ``cmu_hulls``; slow to build, needs the data)."""
    import kimimaro
    from skimage.morphology import skeletonize

    from jaxskel.prune import prune_graph
    from jaxskel.scoop import scoop_skeleton

    grid = GridSpec()
    if source == "synthetic":
        names = [f"{pose}@{yaw:g}deg" for pose, yaw in VOLUMES]
        volumes = [synthetic_body(pose, grid, np.deg2rad(yaw))[0] for pose, yaw in VOLUMES]
    elif source == "cmu":
        hulls = cmu_hulls(1, None if not quick else ("13_18", "16_11"))
        names, volumes = [h[0] for h in hulls], [h[1] for h in hulls]
    else:
        raise ValueError(f"run: source must be 'synthetic' or 'cmu', got {source!r}")
    reps_fast, reps_peer = (20, 2) if quick else (200, 5)

    # the grid's origin does not change the work; the paper's grid shape and voxel size are what matter
    def jaxskel_frame(occ):
        return prune_graph(scoop_skeleton(occ, grid).graph)

    def jaxskel_scoop(occ):
        return scoop_skeleton(occ, grid)

    def kimimaro_frame(occ):
        # TEASAR with physical units in mm; scale/const as kimimaro's README suggests for a ~30 mm
        # invalidation ball; no dust removal (the hulls are clean), no border fixing (one block).
        return kimimaro.skeletonize(
            occ.astype(np.uint8),
            teasar_params={"scale": 1.5, "const": 30},
            anisotropy=(grid.voxel_size * 1e3,) * 3,
            dust_threshold=0,
            progress=False,
            fix_branching=True,
            fix_borders=False,
            parallel=1,
        )

    def skimage_frame(occ):
        return skeletonize(occ)

    samples: dict[str, list[float]] = {"jaxskel": [], "jaxskel_scoop": [], "kimimaro": [], "skimage": []}
    nodes, ends = [], []
    for occ in volumes:
        for fn in (jaxskel_frame, jaxskel_scoop, kimimaro_frame, skimage_frame):
            fn(occ)  # warm-up (imports, caches)
        # interleave the methods so that machine load affects them alike
        for _ in range(reps_peer):
            samples["kimimaro"] += _median_ms(kimimaro_frame, occ, 1)
            samples["skimage"] += _median_ms(skimage_frame, occ, 1)
            samples["jaxskel"] += _median_ms(jaxskel_frame, occ, reps_fast // reps_peer)
            samples["jaxskel_scoop"] += _median_ms(jaxskel_scoop, occ, reps_fast // reps_peer)
        g = jaxskel_frame(occ)
        nodes.append(g.n_nodes)
        ends.append(len(g.end_nodes()))
    med = {k: float(np.median(v)) for k, v in samples.items()}
    return {
        "jaxskel_ms": med["jaxskel"],
        "kimimaro_ms": med["kimimaro"],
        "skimage_ms": med["skimage"],
        "n_voxels": int(np.median([int(v.sum()) for v in volumes])),
        "jaxskel_scoop_ms": med["jaxskel_scoop"],
        "jaxskel_p10_ms": float(np.percentile(samples["jaxskel"], 10)),
        "speedup_vs_kimimaro": med["kimimaro"] / med["jaxskel"],
        "source": source,
        "volumes": names,
        "n_voxels_each": [int(v.sum()) for v in volumes],
        "n_nodes_pruned": nodes,
        "n_end_nodes_pruned": ends,
        "grid": {"shape": list(grid.shape), "voxel_size": grid.voxel_size},
        "quick": quick,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument(
        "--source",
        choices=("synthetic", "cmu"),
        default="synthetic",
        help="synthetic voxel bodies (default) or carved hulls of CMU frames (needs the data)",
    )
    parser.add_argument("--out", help="write the JSON entry to this file")
    args = parser.parse_args(argv)
    res = run(quick=args.quick, source=args.source)
    print(f"{'method':<28}{'ms/frame (median)':>18}")
    for key, label in (
        ("jaxskel_ms", "jaxskel scoop+prune"),
        ("jaxskel_scoop_ms", "jaxskel scoop only"),
        ("kimimaro_ms", "kimimaro (TEASAR)"),
        ("skimage_ms", "skimage skeletonize (Lee)"),
    ):
        print(f"{label:<28}{res[key]:>18.3f}")
    print(f"voxels per volume: {res['n_voxels_each']}; speed-up vs kimimaro: {res['speedup_vs_kimimaro']:.1f}x")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
