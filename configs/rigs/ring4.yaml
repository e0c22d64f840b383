# An example rig: 4 cameras of jaxskel.camera.ring_rig(n_cameras=4) (a ring of radius 4.5 m around
# the origin at heights 1.0 and 2.5 m, all looking at (0, 0, 1) m, 65 degree horizontal field of
# view, 640 x 480 pixels, no distortion), written by jaxskel.calib.save_rig; read it back with
# jaxskel.calib.load_rig, or name it as rig.file in an experiment config.
#
# Schema (format jaxskel-rig, version 1):
#   format   "jaxskel-rig" (required)
#   version  1 (required)
#   units    "metres" (optional; the only unit accepted)
#   cameras  a non-empty list; every camera has the same image size and a unique name:
#     name    string
#     width   image width in pixels (positive integer)
#     height  image height in pixels (positive integer)
#     K       3x3 camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], pixels
#     R       3x3 rotation world -> camera (orthonormal, det +1)
#     t       translation world -> camera, metres
#     dist    OpenCV distortion (k1, k2, p1, p2, k3) (optional; default none)
#
# Conventions (OpenCV's): the world is in metres with z up and the floor at z = 0. A world point X
# is at x_c = R X + t in the camera, which looks along +z_c with x_c to the right and y_c down;
# pixel (u, v) = (column, row) = (fx x + s y + cx, fy y + cy) of the distorted normalised point
# (x, y) of (x_c / z_c, y_c / z_c), with pixel centres at integer coordinates. The camera centre
# is -R^T t.
format: jaxskel-rig
version: 1
units: metres
cameras:
- name: cam0
  width: 640
  height: 480
  K:
  - [502.2993846775969, 0.0, 319.5]
  - [0.0, 502.2993846775969, 239.5]
  - [0.0, 0.0, 1.0]
  R:
  - [0.0, 1.0, -0.0]
  - [-0.0, 0.0, -1.0]
  - [-1.0, 0.0, 0.0]
  t: [0.0, 1.0, 4.5]
  dist: [0.0, 0.0, 0.0, 0.0, 0.0]
- name: cam1
  width: 640
  height: 480
  K:
  - [502.2993846775969, 0.0, 319.5]
  - [0.0, 502.2993846775969, 239.5]
  - [0.0, 0.0, 1.0]
  R:
  - [-1.2246467991473532e-16, -1.0, 0.0]
  - [0.0, -0.0, -1.0]
  - [1.0, -1.2246467991473532e-16, 0.0]
  t: [1.232595164407831e-32, 1.0, 4.5]
  dist: [0.0, 0.0, 0.0, 0.0, 0.0]
- name: cam2
  width: 640
  height: 480
  K:
  - [502.2993846775969, 0.0, 319.5]
  - [0.0, 502.2993846775969, 239.5]
  - [0.0, 0.0, 1.0]
  R:
  - [-1.0, 6.123233995736766e-17, 0.0]
  - [1.9363366072701937e-17, 0.31622776601683794, -0.9486832980505138]
  - [-5.809009821810581e-17, -0.9486832980505138, -0.31622776601683794]
  t: [0.0, 0.9486832980505137, 5.059644256269406]
  dist: [0.0, 0.0, 0.0, 0.0, 0.0]
- name: cam3
  width: 640
  height: 480
  K:
  - [502.2993846775969, 0.0, 319.5]
  - [0.0, 502.2993846775969, 239.5]
  - [0.0, 0.0, 1.0]
  R:
  - [1.0, -1.8369701987210297e-16, 0.0]
  - [-5.809009821810581e-17, -0.31622776601683794, -0.9486832980505138]
  - [1.7427029465431742e-16, 0.9486832980505138, -0.31622776601683794]
  t: [0.0, 0.9486832980505137, 5.059644256269406]
  dist: [0.0, 0.0, 0.0, 0.0, 0.0]
