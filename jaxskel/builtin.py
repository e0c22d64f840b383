"""Built-in data that needs no download: a skeleton with CMU's bone names and a procedural walk.

The skeleton (``jaxskel/data/builtin.asf``, authored for jaxskel) is an adult of about 1.75 m
standing with its arms hanging; the motion is a straight walk with arm swing at about 1.3 m/s. Both
go through :func:`jaxskel.mocap.forward_kinematics` like any CMU trial.
"""

from __future__ import annotations

from importlib import resources

import numpy as np

from jaxskel.errors import InputError
from jaxskel.mocap import AsfSkeleton, Motion, forward_kinematics, read_asf, rest_positions

WALK_SPEED = 1.3  # m/s, a normal adult walking speed
STRIDE = 1.3  # m per gait cycle (two steps): cadence 2 * 1.3 / 1.3 = 2 steps/s
# Height of the ball of the foot, toe tip and (ankle - 4.5 cm) above the floor in the zero pose;
# the walk keeps the lowest of them at this height so the stance foot stands on the floor.
SOLE_CLEARANCE = 0.035  # m

_CACHE: dict[str, AsfSkeleton] = {}


def builtin_skeleton() -> AsfSkeleton:
    """The built-in skeleton: CMU bone names and hierarchy, about 1.75 m tall, lengths in metres."""
    if "skeleton" not in _CACHE:
        with resources.as_file(resources.files("jaxskel") / "data" / "builtin.asf") as path:
            _CACHE["skeleton"] = read_asf(path)
    return _CACHE["skeleton"]


def builtin_motion(seconds: float | int = 4.0, fps: float | int = 120.0) -> Motion:
    """A procedural walk of the built-in skeleton, ``seconds`` long at ``fps`` frames per second.

    The subject walks straight ahead (ASF +z, world -y after the z-up conversion) at
    :data:`WALK_SPEED`, centred so that it passes the origin half-way. Hips, knees and ankles follow
    smooth periodic angle curves (hip flexion 5 +- 20 degrees, knee flexion up to 50 degrees in
    swing, foot kept level), the arms swing opposite to the legs with slightly bent elbows, the
    pelvis and thorax counter-rotate. The root height is set per frame so that the lower foot's
    sole is on the floor. Angles in degrees, translations in metres (see :class:`Motion`).
    """
    if not seconds > 0 or not fps > 0:
        raise InputError(f"builtin_motion: expected seconds > 0 and fps > 0, got seconds={seconds}, fps={fps}")
    skeleton = builtin_skeleton()
    n_frames = max(1, int(round(seconds * fps)))
    t = np.arange(n_frames) / fps
    phase_l = 2 * np.pi * (WALK_SPEED / STRIDE) * t
    phase_r = phase_l + np.pi

    def hip_flexion(phase):  # max flexion at heel strike (phase pi/2), max extension at toe-off
        return 5.0 + 20.0 * np.sin(phase)

    def knee_flexion(phase):  # peak in early swing, nearly straight through stance
        return 5.0 + 45.0 * np.maximum(0.0, np.cos(phase + np.pi / 6)) ** 2

    angles: dict[tuple[str, str], np.ndarray] = {}
    for side, phase in (("l", phase_l), ("r", phase_r)):
        hip, knee = hip_flexion(phase), knee_flexion(phase)
        # With zero axes every leg rx turns about the lateral axis: negative swings the limb forward.
        angles[(f"{side}femur", "rx")] = -hip
        angles[(f"{side}tibia", "rx")] = knee
        angles[(f"{side}foot", "rx")] = hip - knee  # foot level: the chain's pitch sums to zero
        # Arms swing with the opposite leg; elbows flex a little more when the arm is forward.
        forward = 3.0 + 15.0 * np.sin(phase + np.pi)
        angles[(f"{side}humerus", "rx")] = -forward
        angles[(f"{side}radius", "rx")] = -(15.0 + 0.5 * np.maximum(forward, 0.0))
    angles[("root", "ry")] = -4.0 * np.sin(phase_l)  # pelvis turns with the forward leg
    angles[("root", "rz")] = 2.0 * np.sin(phase_l)
    angles[("upperback", "ry")] = 3.0 * np.sin(phase_l)  # thorax counter-rotates
    angles[("thorax", "ry")] = 3.0 * np.sin(phase_l)
    angles[("lowerback", "rx")] = np.full(n_frames, 4.0)  # slight forward lean ...
    angles[("head", "rx")] = np.full(n_frames, -4.0)  # ... with the gaze kept level

    values = np.zeros((n_frames, len(skeleton.channels)))
    for k, channel in enumerate(skeleton.channels):
        if channel in angles:
            values[:, k] = angles[channel]
    column = {c: k for k, c in enumerate(skeleton.channels)}
    values[:, column[("root", "tz")]] = WALK_SPEED * (t - t[-1] / 2)
    values[:, column[("root", "tx")]] = -0.02 * np.cos(phase_l)  # weight shifts over the stance foot

    # Root height: stand the lower foot on the floor in every frame. The sole is approximated by
    # the ball of the foot, the toe tip and the ankle lowered by its zero-pose height above the ball.
    values[:, column[("root", "ty")]] = 0.0
    positions, names = forward_kinematics(skeleton, Motion(values, skeleton.channels, float(fps)))
    rest, _ = rest_positions(skeleton)
    index = {n: i for i, n in enumerate(names)}
    sole = []
    for s in "lr":
        heel_drop = rest[index[f"{s}tibia"], 2] - rest[index[f"{s}foot"], 2]
        sole += [
            positions[:, index[f"{s}tibia"], 2] - heel_drop,
            positions[:, index[f"{s}foot"], 2],
            positions[:, index[f"{s}toes"], 2],
        ]
    values[:, column[("root", "ty")]] = SOLE_CLEARANCE - np.min(sole, axis=0)
    return Motion(values, skeleton.channels, float(fps), path=None)
