"""jaxskel: skeletal-graph human pose estimation from multi-view silhouettes, in JAX.

An implementation of Straka et al., "Skeletal graph based human pose estimation in real-time"
(BMVC 2011). One module per pipeline stage; see the README's architecture section.

The public API, importable from the package (each name loads its module on first use, so
``import jaxskel`` stays cheap)::

    rig = jaxskel.ring_rig(n_cameras=8)                  # or load_rig / load_opencv_rig
    skeleton, motion = jaxskel.load_cmu_trial(folder, "13_29")
    estimator = jaxskel.PoseEstimator(rig, jaxskel.template_from_asf(skeleton))
    estimate = estimator(silhouettes)                    # (C, H, W) -> PoseEstimate

- the estimator: :class:`PoseEstimator`, :func:`estimate_pose`, :func:`estimate_sequence`,
  :class:`PoseEstimate`, :class:`PipelineOptions` and :data:`PAPER_OPTIONS` (the paper's method alone);
- rigs: :func:`load_rig`, :func:`load_opencv_rig`, :func:`ring_rig`, :class:`Rig`, :class:`Camera`;
- motion capture and templates: :func:`read_asf`, :func:`read_amc`, :func:`load_cmu_trial`,
  :func:`forward_kinematics`, :func:`template_from_asf`, :func:`render_silhouettes`;
- the stages, in the paper's order: :func:`make_carver` and :func:`carve_frame` (carving),
  :func:`scoop_skeleton`, :func:`prune_graph`, :func:`label_graph`, :func:`fit_from_labels`;
- experiments: :func:`load_config`, :func:`run_experiment` (``jaxskel run CONFIG``).

Entry names differ from module names, so none of them hides a submodule.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> (module, attribute); a tuple of modules: the first of them that has the attribute.
_EXPORTS = {
    "PoseEstimator": ("jaxskel.pipeline", "PoseEstimator"),
    "PoseEstimate": ("jaxskel.pipeline", "PoseEstimate"),
    "PipelineOptions": ("jaxskel.pipeline", "PipelineOptions"),
    "PAPER_OPTIONS": ("jaxskel.pipeline", "PAPER_OPTIONS"),
    "estimate_pose": ("jaxskel.pipeline", "estimate_pose"),
    "estimate_sequence": ("jaxskel.pipeline", "estimate_sequence"),
    "Rig": ("jaxskel.camera", "Rig"),
    "Camera": ("jaxskel.camera", "Camera"),
    "ring_rig": ("jaxskel.camera", "ring_rig"),
    "load_rig": (("jaxskel.calib", "jaxskel.camera"), "load_rig"),
    "load_opencv_rig": (("jaxskel.calib", "jaxskel.camera"), "load_opencv_rig"),
    "read_asf": ("jaxskel.mocap", "read_asf"),
    "read_amc": ("jaxskel.mocap", "read_amc"),
    "load_cmu_trial": ("jaxskel.mocap", "load_cmu_trial"),
    "forward_kinematics": ("jaxskel.mocap", "forward_kinematics"),
    "template_from_asf": ("jaxskel.skeleton", "template_from_asf"),
    "render_silhouettes": ("jaxskel.render", "render_silhouettes"),
    "make_carver": ("jaxskel.carve", "make_carver"),
    "carve_frame": ("jaxskel.carve", "carve_frame"),
    "scoop_skeleton": ("jaxskel.scoop", "scoop_skeleton"),
    "prune_graph": ("jaxskel.prune", "prune_graph"),
    "label_graph": ("jaxskel.match", "label_graph"),
    "fit_from_labels": ("jaxskel.fit", "fit_from_labels"),
    "load_config": ("jaxskel.config", "load_config"),
    "run_experiment": ("jaxskel.experiment", "run_config"),
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'jaxskel' has no attribute {name!r}")
    modules, attribute = _EXPORTS[name]
    for module_name in (modules,) if isinstance(modules, str) else modules:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name != module_name:
                raise
            continue
        if hasattr(module, attribute):
            value = getattr(module, attribute)
            globals()[name] = value
            return value
    raise AttributeError(f"module 'jaxskel' has no attribute {name!r} ({attribute} not found in {modules})")


def __dir__():
    return sorted(set(globals()) | set(__all__))
