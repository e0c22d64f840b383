"""Speed of space carving at the paper's settings: 10 cameras, 640 x 480, a 96 x 96 x 128 grid of 15 mm.

Input: silhouettes of the built-in procedural walk (no data needed) rendered from the default ring
rig, the same frames for every peer. Reported (medians after compilation, many repetitions):

- ``jaxskel_ms``: one frame through :func:`jaxskel.carve.carve_frame` -- grid placement from the
  silhouettes, the carve, the occupancy back as NumPy -- from NumPy silhouettes;
- ``batched_ms``: per frame, ``F`` frames at once through :func:`jaxskel.carve.carve_batch`;
- ``numpy_ms``: :func:`jaxskel.carve.carve_hull_numpy`, the same rule in plain NumPy, on the grid
  ``carve_frame`` chose (the voxels are checked equal);
- ``hull_ms``: :meth:`Carver.hull` on a fixed grid with the silhouettes already on the device;
  ``dense_ms``: the fallback that tests every voxel; ``*_cpu_ms``: CPU time of this process (less
  disturbed than wall time when other jobs share the machine; XLA may use several threads).

    python benchmarks/bench_carve.py [--quick] [--out FILE]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import machine, median_ms, write_json  # noqa: E402

from jaxskel import carve, render
from jaxskel.builtin import builtin_motion, builtin_skeleton
from jaxskel.camera import ring_rig
from jaxskel.mocap import forward_kinematics

BATCH = 8


def run(quick: bool = False) -> dict:
    """Benchmark entry: ``{"jaxskel_ms", "batched_ms", "numpy_ms", "device", "cameras", "grid", ...}``."""
    rig = ring_rig()
    positions, names = forward_kinematics(builtin_skeleton(), builtin_motion(seconds=2.0, fps=30.0))
    n_frames = 4 if quick else BATCH
    frames = [render.render_silhouettes(rig, p, names) for p in positions[:: len(positions) // n_frames][:n_frames]]
    batch = np.stack(frames)
    carver = carve.make_carver(rig)
    repeats = 10 if quick else 40

    results = [carve.carve_frame(f, carver) for f in frames]  # compiles
    carve.carve_batch(batch, carver)
    # Rounds alternate a pass of single frames with a few batches, so that both see the same load on
    # a shared machine while each runs in its steady state (a batch right after single frames runs
    # 30-50 % slower, its kernels and buffers cold).
    single, single_cpu, batched, batched_cpu = [], [], [], []
    for r in range(max(2, repeats // 4)):
        for f in frames:
            wall, cpu = time.perf_counter(), time.process_time()
            carve.carve_frame(f, carver)
            single.append(time.perf_counter() - wall)
            single_cpu.append(time.process_time() - cpu)
        for _ in range(3):
            wall, cpu = time.perf_counter(), time.process_time()
            carve.carve_batch(batch, carver)
            batched.append((time.perf_counter() - wall) / len(batch))
            batched_cpu.append((time.process_time() - cpu) / len(batch))
    single_ms, single_cpu_ms = 1e3 * statistics.median(single), 1e3 * statistics.median(single_cpu)
    batched_ms, batched_cpu_ms = 1e3 * statistics.median(batched), 1e3 * statistics.median(batched_cpu)

    on_device = [jax.device_put(f) for f in frames]
    origin = results[0].grid.origin
    jax.block_until_ready(carver.hull(on_device[0], origin))
    hull_ms = median_ms(lambda f: jax.block_until_ready(carver.hull(f, origin)), on_device, repeats)
    dense = carver._kernels["single"]
    vs, mv = carver._scalars
    origin_device = jax.numpy.asarray(origin, jax.numpy.float32)

    def dense_carve(f):
        occupied, flat, _ = dense["dense"](f, carver.cams, origin_device, vs, mv)
        return jax.block_until_ready(dense["write"](occupied, flat))

    dense_carve(on_device[0])
    dense_ms = median_ms(dense_carve, on_device, max(3, repeats // 4))

    checked = frames[: 2 if quick else 3]
    times = []
    for i, f in enumerate(checked):
        start = time.perf_counter()
        reference = carve.carve_hull_numpy(f, rig, results[i].grid)
        times.append(time.perf_counter() - start)
        differ = int((reference != results[i].occupancy).sum())
        assert differ <= 1e-3 * reference.size, f"carve_frame and the NumPy reference differ in {differ} voxels"
    numpy_ms = 1e3 * statistics.median(times)

    H, W = rig.image_shape
    return {
        "stage": "carve",
        "jaxskel_ms": single_ms,
        "batched_ms": batched_ms,
        "numpy_ms": numpy_ms,
        "hull_ms": hull_ms,
        "dense_ms": dense_ms,
        "jaxskel_cpu_ms": single_cpu_ms,
        "batched_cpu_ms": batched_cpu_ms,
        "device": jax.default_backend(),
        "device_name": str(jax.devices()[0]),
        "cameras": len(rig),
        "grid": list(carver.grid_shape),
        "voxel_size_m": carver.voxel_size,
        "resolution": [W, H],
        "frames": len(frames),
        "batch": len(batch),
        "repeats": repeats,
        "samples": {"single": len(single), "batched": len(batched)},
        "occupied_voxels_median": int(statistics.median(r.n_occupied for r in results)),
        "statuses": sorted({r.status for r in results}),
        "overflow_frames": int(sum(r.overflow for r in results)),
        "capacities": {"blocks_8": carver.block_capacity, "sub_blocks_4": carver.sub_capacity},
        "fast_path": "coarse-to-fine block tests (pooled summed-area tables) -> 4^3 candidate blocks, staged jits",
        "machine": machine(),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and repetitions")
    parser.add_argument("--out", help="write the JSON entry here")
    args = parser.parse_args(argv)
    r = run(quick=args.quick)
    print(f"carve on {r['device']} ({r['device_name']}): {r['cameras']} cameras at {r['resolution'][0]}x{r['resolution'][1]}, "
          f"grid {'x'.join(map(str, r['grid']))}, {r['frames']} frames, {r['samples']['single']} single / {r['samples']['batched']} batched runs (medians)")
    for key, label in (("jaxskel_ms", "carve_frame (placement + carve)"), ("batched_ms", f"carve_batch, per frame (F={r['batch']})"),
                       ("numpy_ms", "NumPy reference"), ("hull_ms", "Carver.hull (fixed grid, on device)"),
                       ("dense_ms", "dense fallback (every voxel)"), ("jaxskel_cpu_ms", "carve_frame, process CPU time"),
                       ("batched_cpu_ms", "carve_batch, process CPU time / frame")):
        print(f"  {label:40s} {r[key]:9.2f} ms")
    write_json(args.out, r)


if __name__ == "__main__":
    main()
