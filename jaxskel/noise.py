"""Silhouette corruption for robustness experiments (``configs/noise.yaml``).

Every corruption is drawn from a random generator seeded by the config's seed and the frame's
identity, so a run repeats exactly, in any order and on any worker.
"""

from __future__ import annotations

import zlib

import numpy as np
from jaxtyping import Bool
from scipy import ndimage

from jaxskel.errors import ConfigError


def frame_rng(seed: int, key) -> np.random.Generator:
    """A generator that depends only on ``seed`` and ``key`` (not on Python's per-process hash seed)."""
    return np.random.default_rng([seed, zlib.crc32(repr(key).encode())])


def corrupt_silhouettes(
    silhouettes: Bool[np.ndarray, "C H W"], noise, rig=None, positions=None, names=None, key=()
) -> Bool[np.ndarray, "C H W"]:
    """Apply the corruptions of a :class:`~jaxskel.config.NoiseConfig`; returns the input when all are off.

    - ``boundary_jitter_px`` r > 0: each camera's silhouette is eroded or dilated (chosen at random)
      by a random radius in 1..r pixels, so its boundary moves in or out.
    - ``hole_rate`` > 0: a Poisson number (that mean) of discs of ``hole_radius_px`` cut out of each
      camera's foreground at random foreground pixels.
    - ``missing_limb``: the named limb's body parts (e.g. ``HandL``: the left forearm and hand) are
      removed from camera ``missing_limb_camera``'s silhouette (re-rendered without them).
    """
    if noise.boundary_jitter_px <= 0 and noise.hole_rate <= 0 and noise.missing_limb is None:
        return silhouettes
    rng = frame_rng(noise.seed, key)
    out = np.array(silhouettes, dtype=bool, copy=True)
    if noise.missing_limb is not None:
        out[noise.missing_limb_camera] = _without_limb(out, noise, rig, positions, names)
    if noise.boundary_jitter_px > 0:
        for c in range(out.shape[0]):
            radius = int(rng.integers(1, noise.boundary_jitter_px + 1))
            structure = _disc(radius)
            if rng.random() < 0.5:
                out[c] = ndimage.binary_erosion(out[c], structure)
            else:
                out[c] = ndimage.binary_dilation(out[c], structure)
    if noise.hole_rate > 0:
        disc = _disc(noise.hole_radius_px)
        for c in range(out.shape[0]):
            rows, cols = np.nonzero(out[c])
            count = int(rng.poisson(noise.hole_rate))
            if not len(rows) or not count:
                continue
            centres = rng.integers(0, len(rows), size=count)
            holes = np.zeros_like(out[c])
            holes[rows[centres], cols[centres]] = True
            out[c] &= ~ndimage.binary_dilation(holes, disc)
    return out


# Body parts (jaxskel.body.PART_NAMES) that make up each limb for ``missing_limb``.
LIMB_PARTS = {
    "HandL": ("forearm_l", "hand_l"),
    "HandR": ("forearm_r", "hand_r"),
    "FootL": ("shin_l", "foot_l"),
    "FootR": ("shin_r", "foot_r"),
    "ArmL": ("upperarm_l", "forearm_l", "hand_l"),
    "ArmR": ("upperarm_r", "forearm_r", "hand_r"),
}


def _without_limb(silhouettes, noise, rig, positions, names):
    from jaxskel import body, render

    if noise.missing_limb not in LIMB_PARTS:
        raise ConfigError(f"expected one of {sorted(LIMB_PARTS)}, got {noise.missing_limb!r}", key="noise.missing_limb")
    if not 0 <= noise.missing_limb_camera < silhouettes.shape[0]:
        raise ConfigError(
            f"expected a camera index below {silhouettes.shape[0]}, got {noise.missing_limb_camera}",
            key="noise.missing_limb_camera",
        )
    drop = set(LIMB_PARTS[noise.missing_limb])
    unknown = drop - set(body.PART_NAMES)
    if unknown:
        raise ConfigError(f"body has no parts {sorted(unknown)} (parts: {body.PART_NAMES})", key="noise.missing_limb")
    polytopes = body.body_polytopes(positions, names)
    kept = [(p, n) for p, n in zip(polytopes, body.PART_NAMES) if n not in drop]
    camera = rig.cameras[noise.missing_limb_camera]
    parts = render.convex_parts([p for p, _ in kept], [n for _, n in kept])
    return render.render_parts(camera, parts)[0]


def _disc(radius: int) -> np.ndarray:
    r = int(radius)
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return x * x + y * y <= r * r
