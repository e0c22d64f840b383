"""Motion capture: Acclaim ASF/AMC (CMU) and BVH parsing, and forward kinematics for all frames at once.

World frame of the package: metres, z up, floor at z = 0. ASF/AMC and BVH files are y up; positions
are converted with ``(x, y, z) -> (x, -z, y)`` (a proper rotation of +90 degrees about x, so left
stays left). CMU's own floor is kept: CMU's y = 0 becomes z = 0 (CMU subjects stand on y ~ 0), so
no per-sequence shift is applied.

Modules: :mod:`~jaxskel.mocap.asf` (skeletons), :mod:`~jaxskel.mocap.amc` (motions, CMU trials),
:mod:`~jaxskel.mocap.fk` (rotations, forward kinematics, the y-up -> z-up conversion) and
:mod:`~jaxskel.mocap.bvh` (BVH files). Their public names are re-exported here.
"""

from jaxskel.mocap.amc import (
    CMU_FRAME_RATE,
    MAX_FRAME_DIGITS,
    Motion,
    load_cmu_trial,
    read_amc,
    write_amc,
    zero_motion,
)
from jaxskel.mocap.asf import (
    CMU_LENGTH_SCALE,
    METRES_PER_INCH,
    ROTATION_DOFS,
    TRANSLATION_DOFS,
    AsfBone,
    AsfSkeleton,
    read_asf,
)
from jaxskel.mocap.bvh import (
    MAX_BVH_DEPTH,
    BvhMotion,
    asf_to_bvh,
    bvh_forward_kinematics,
    read_bvh,
    write_bvh,
)
from jaxskel.mocap.fk import Y_UP_TO_Z_UP, forward_kinematics, rest_positions

__all__ = [
    "CMU_FRAME_RATE",
    "CMU_LENGTH_SCALE",
    "MAX_BVH_DEPTH",
    "MAX_FRAME_DIGITS",
    "METRES_PER_INCH",
    "ROTATION_DOFS",
    "TRANSLATION_DOFS",
    "Y_UP_TO_Z_UP",
    "AsfBone",
    "AsfSkeleton",
    "BvhMotion",
    "Motion",
    "asf_to_bvh",
    "bvh_forward_kinematics",
    "forward_kinematics",
    "load_cmu_trial",
    "read_amc",
    "read_asf",
    "read_bvh",
    "rest_positions",
    "write_amc",
    "write_bvh",
    "zero_motion",
]
