"""Test set-up: runtime shape checks (jaxtyping + beartype), strict rank promotion, data location.

Tests that need ``$JAXSKEL_DATA`` use the ``data_root``/``cmu_dir`` fixtures: they skip when the data
are missing on a developer's machine and fail under ``CI=true``.
"""

import os
from pathlib import Path

import jax
import pytest
from jaxtyping import install_import_hook

jax.config.update("jax_numpy_rank_promotion", "raise")

import importlib  # noqa: E402
import pkgutil  # noqa: E402

# Every module of the package is imported inside the hook, so every annotated function is checked.
with install_import_hook("jaxskel", "beartype.beartype"):
    import jaxskel

    for _module in pkgutil.walk_packages(jaxskel.__path__, "jaxskel."):
        importlib.import_module(_module.name)

from jaxskel import datasets  # noqa: E402

# A relative JAXSKEL_DATA (the README's ``../shared/data``) names a folder beside the checkout; tests
# that change directory (the notebook's) must still find it.
if os.environ.get(datasets.ENV_VAR):
    os.environ[datasets.ENV_VAR] = str(Path(os.environ[datasets.ENV_VAR]).resolve())


def _require(path):
    if path is None or not path.is_dir():
        message = f"test data not found (set {datasets.ENV_VAR}); looked for {path}"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def data_root():
    return _require(datasets.data_root(required=False))


@pytest.fixture(scope="session")
def cmu_dir(data_root):
    return _require(data_root / "cmu")


@pytest.fixture(scope="session")
def silhouettes_dir(data_root):
    return _require(data_root / "silhouettes")


@pytest.fixture(scope="module")
def walk():
    """The estimator of the built-in walk's ring rig, with the walk (1 s) and its CMU joints."""
    from jaxskel import builtin, mocap, pipeline, skeleton
    from jaxskel.camera import ring_rig

    skel = builtin.builtin_skeleton()
    positions, names = mocap.forward_kinematics(skel, builtin.builtin_motion(seconds=1.0))
    rig = ring_rig(center_xy=tuple(positions[:, 0, :2].mean(0)), target=(*positions[:, 0, :2].mean(0), 1.0))
    estimator = pipeline.PoseEstimator(rig, skeleton.template_from_asf(skel))
    return estimator, rig, positions, names, skeleton.cmu_joints(positions, names)
