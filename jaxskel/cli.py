"""The ``jaxskel`` command: demo, run, estimate, bench, data.

Errors of the package's own types (and OSErrors: unreadable or unwritable paths) end the command with
a one-line message and exit code 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

from jaxskel.errors import ConfigError, JaxskelError


def _cmd_demo(args) -> int:
    from jaxskel import demo

    demo.run_demo(out_dir=Path(args.out), n_cameras=args.cameras)
    return 0


def _cmd_run(args) -> int:
    from jaxskel import experiment as runner

    try:
        runner.run_config(
            Path(args.config),
            overrides=args.set or [],
            out_dir=None if args.out is None else Path(args.out),
            scheduler=args.scheduler,
            workers=args.workers,
            progress=not args.quiet,
        )
    except ConfigError as err:
        if err.path is not None:
            raise
        # Keys checked while running (data.cmu_dir, rig.file) belong to the config named on the
        # command line, the files it extends or a --set.
        from jaxskel.config import locate_in_config

        raise locate_in_config(err, args.config, args.set or []) from err
    return 0


def _cmd_estimate(args) -> int:
    from jaxskel import estimate_cli

    estimate_cli.estimate_folder(
        rig=Path(args.rig),
        silhouettes=Path(args.silhouettes),
        out_dir=Path(args.out),
        up_axis=args.up_axis,
        subject_height=args.height,
        figures=not args.no_figures,
        threshold=args.threshold,
        pattern=args.mask_glob,
        head_at_top=args.head_at_top,
    )
    return 0


def _cmd_bench(args) -> int:
    from jaxskel import bench

    bench.main(out=None if args.out is None else Path(args.out), quick=args.quick, stages=args.stages)
    return 0


def _cmd_data(args) -> int:
    from jaxskel import download

    download.download_cmu(args.trials, Path(args.dir), base_url=args.base_url, progress=not args.quiet)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxskel", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.add_argument(
        "--cpus",
        type=int,
        metavar="N",
        help="run on N of this machine's CPUs, so that JAX computes with N threads (Linux; default: "
        "all). One thread labels and fits a frame faster, carving is slower: see the README",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="run the pipeline on the built-in motion and write figures + metrics.json")
    demo.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    demo.add_argument("--cameras", type=int, default=10, help="number of cameras of the ring rig (default 10)")
    demo.set_defaults(func=_cmd_demo)

    run = sub.add_parser("run", help="run an experiment config (configs/*.yaml)")
    run.add_argument("config")
    run.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)")
    run.add_argument("--out", help="output folder (default: runs/<config name>)")
    run.add_argument("--scheduler", help="Dask scheduler address; 'local' starts a local cluster")
    run.add_argument("--workers", type=int, help="local worker processes (default: the number of cores)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(func=_cmd_run)

    est = sub.add_parser("estimate", help="estimate skeletons from your own calibrated silhouettes")
    est.add_argument("--rig", required=True, help="rig YAML, or a folder of <camera>/config.xml OpenCV calibrations")
    est.add_argument("--silhouettes", required=True, help="folder of <camera>/<frame>.png masks")
    est.add_argument("--out", required=True, help="output folder")
    est.add_argument("--up-axis", default="z", help="world axis that points up in the calibration: x, y, z, -x, -y, -z")
    est.add_argument(
        "--height", type=float, default=1.75, help="subject stature in metres for the template (default 1.75)"
    )
    est.add_argument(
        "--threshold",
        type=int,
        default=0,
        help="foreground when the mask value exceeds this (default 0: any non-zero; ~127 for JPEG masks)",
    )
    est.add_argument(
        "--mask-glob", default="*", help="glob selecting the mask files in each camera folder (default: all images)"
    )
    est.add_argument(
        "--head-at-top",
        action="store_true",
        help="the highest voxel is the head (the paper's assumption; no hands above the head)",
    )
    est.add_argument("--no-figures", action="store_true", help="skip the per-frame figures")
    est.set_defaults(func=_cmd_estimate)

    bench = sub.add_parser("bench", help="per-stage speed against peers; prints a table, writes JSON")
    bench.add_argument("--out", help="JSON file (default: bench.json)")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions")
    bench.add_argument("--stages", nargs="*", help="only these stages")
    bench.set_defaults(func=_cmd_bench)

    data = sub.add_parser("data", help="download data")
    data_sub = data.add_subparsers(dest="dataset", required=True)
    cmu = data_sub.add_parser("cmu", help="download CMU trials and their subjects' ASF files")
    cmu.add_argument("trials", nargs="+", help="trial names such as 13_29")
    cmu.add_argument("--dir", default="data/cmu", help="target folder (<subject>/<subject>.asf, <trial>.amc)")
    cmu.add_argument("--base-url", default=None, help="mirror URL (default: the CMU mocap site)")
    cmu.add_argument("--quiet", action="store_true")
    cmu.set_defaults(func=_cmd_data)
    return parser


def _one_line(err: BaseException) -> str:
    return " ".join(part.strip() for part in str(err).splitlines() if part.strip())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.cpus is not None:
            from jaxskel import threads

            threads.limit_cpus(args.cpus)
        return int(args.func(args) or 0)
    except JaxskelError as err:
        if args.debug:
            traceback.print_exc()
        print(f"jaxskel: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except OSError as err:
        # A file or folder the command cannot read or write (permissions, a file where a folder belongs).
        if args.debug:
            traceback.print_exc()
        print(f"jaxskel: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxskel: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
