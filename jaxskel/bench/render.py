"""Speed of silhouette rendering: frames per second for the default 10-camera rig at 640 x 480.

The body walks (the built-in procedural walk, 2 s around the capture centre); every frame builds
the body's convex parts and renders all cameras, as batch evaluation of a sequence does. Reported
(medians over frames): the whole frame (wall and process CPU time), its two halves (body parts, rasterising), and a peer on the
same input in the same process: the generic point-in-polygon rasteriser (the one used for cameras
with distortion) applied to the same pinhole cameras. Trimesh ray casting is not run as a peer: at
about 1 ms per ray it would take over an hour per frame.

    jaxskel bench --stages render    (or python -m jaxskel.bench.render [--quick] [--out FILE])
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jaxskel import render
from jaxskel.bench.timing import machine, median_ms, write_json
from jaxskel.body import BodyShape, body_polytopes
from jaxskel.builtin import builtin_motion, builtin_skeleton
from jaxskel.camera import ring_rig
from jaxskel.mocap import forward_kinematics


def run(quick: bool = False) -> dict:
    """Benchmark entry: ``{"fps", "ms_per_frame", "cameras", "resolution": [W, H], ...}`` (medians)."""
    rig = ring_rig()
    shape = BodyShape()
    positions, names = forward_kinematics(builtin_skeleton(), builtin_motion(seconds=2.0, fps=30.0))
    frames = positions[:: 6 if quick else 1]
    render.render_silhouettes(rig, frames[0], names, shape)  # warm the capsule cache

    frame_ms = median_ms(lambda p: render.render_silhouettes(rig, p, names, shape), frames)
    # CPU time of this process: less disturbed than wall time on a machine shared with other jobs
    frame_cpu_ms = median_ms(lambda p: render.render_silhouettes(rig, p, names, shape), frames, clock=time.process_time)
    body_ms = median_ms(lambda p: render.convex_parts(body_polytopes(p, names, shape)), frames)
    parts = [render.convex_parts(body_polytopes(p, names, shape)) for p in frames]
    raster_ms = median_ms(lambda pa: render.render_parts(rig, pa), parts)

    def point_in_polygon(pa):
        out = np.zeros((len(rig),) + rig.image_shape, dtype=bool)
        for i, camera in enumerate(rig.cameras):
            render._render_distorted(camera, pa, out[i])
        return out

    peer_frames = parts[:: 4 if quick else 2]
    peer_ms = median_ms(point_in_polygon, peer_frames)
    assert np.array_equal(point_in_polygon(parts[0]), render.render_parts(rig, parts[0]))  # same images
    H, W = rig.image_shape
    return {
        "stage": "render",
        "fps": 1e3 / frame_ms,
        "ms_per_frame": frame_ms,
        "cpu_ms_per_frame": frame_cpu_ms,
        "cameras": len(rig),
        "resolution": [W, H],
        "frames": len(frames),
        "body_parts_ms": body_ms,
        "rasterise_ms": raster_ms,
        "peers": {"point_in_polygon_rasterise_ms": peer_ms},
        "machine": machine(),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames")
    parser.add_argument("--out", help="write the JSON entry here")
    args = parser.parse_args(argv)
    result = run(quick=args.quick)
    W, H = result["resolution"]
    print(f"render: {result['cameras']} cameras at {W}x{H}, {result['frames']} frames (medians)")
    print(f"  {'whole frame':36s} {result['ms_per_frame']:8.2f} ms  ({result['fps']:.1f} frames/s)")
    print(f"  {'whole frame, CPU time of the process':36s} {result['cpu_ms_per_frame']:8.2f} ms")
    print(f"  {'  body parts':36s} {result['body_parts_ms']:8.2f} ms")
    print(f"  {'  rasterise (row spans)':36s} {result['rasterise_ms']:8.2f} ms")
    print(f"  {'peer: rasterise (point in polygon)':36s} {result['peers']['point_in_polygon_rasterise_ms']:8.2f} ms")
    write_json(args.out, result)


if __name__ == "__main__":
    main()
