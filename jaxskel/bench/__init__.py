"""``jaxskel bench``: every stage beside its peers, in one process, medians after compilation.

Prints a table and writes JSON:
``{"device": ..., "stages": {"render": {...}, "carve": {"jaxskel_ms", "numpy_ms", "batched_ms"},
"scoop": {"jaxskel_ms", "kimimaro_ms", "skimage_ms"}, "match": {"jaxskel_ms", ...}, "fit":
{"jaxskel_ms", ...}, "pipeline": {"ms_per_frame", "fps", "stage_ms"}}}``. ``cpus``: the CPUs the process ran on, which
size JAX's CPU thread pool (``jaxskel --cpus 1 bench`` for one thread, :mod:`jaxskel.threads`).
Scooping, matching and fitting take the carved hulls of real CMU frames when the data are there.
"""

from __future__ import annotations

import importlib.util
import json
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
STAGES = ("render", "carve", "scoop", "match", "fit", "pipeline")
# The paper's §4.5 figures (GTX 280 for carving, one i7 thread for the rest), for the table.
PAPER_MS = {"carve": 10.0, "scoop": 6.0, "fit": 1.0, "pipeline": 1000 / 30}


def _module(stage: str):
    path = HERE / f"bench_{stage}.py"
    spec = importlib.util.spec_from_file_location(f"jaxskel_bench_{stage}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _inputs(stage: str) -> dict:
    """Stages whose benchmark can take carved hulls of real CMU frames get them when the data are there."""
    from jaxskel import datasets

    cmu = datasets.cmu_dir(required=False)
    if stage in ("scoop", "match", "fit") and cmu is not None and cmu.is_dir():
        return {"source": "cmu"}
    return {}


def main(out: Path | None = None, quick: bool = False, stages=None) -> dict:
    import jax

    from jaxskel import threads

    chosen = [s for s in STAGES if not stages or s in stages]
    # The CPUs the process may use size XLA's CPU thread pool (``jaxskel --cpus N bench``).
    report = {"device": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
              "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}", "cpus": list(threads.available_cpus()),
              "quick": quick, "stages": {}}
    for stage in chosen:
        start = time.perf_counter()
        print(f"bench {stage} ...", flush=True)
        report["stages"][stage] = _module(stage).run(quick=quick, **_inputs(stage))
        report["stages"][stage]["bench_seconds"] = round(time.perf_counter() - start, 1)
    print(format_table(report))
    path = Path(out) if out is not None else Path("bench.json")
    path.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {path}")
    return report


def format_table(report: dict) -> str:
    cpus = len(report.get("cpus", ())) or "?"
    lines = [f"device: {report['device']}, {cpus} CPUs", f"{'stage':<10} {'metric':<16} {'value':>10}   paper"]
    for stage, values in report["stages"].items():
        # One level of nesting (e.g. fit's ``cmu`` entry) is shown as ``cmu.ms``.
        flat = {}
        for key, value in values.items():
            if isinstance(value, dict):
                flat.update({f"{key}.{k}": v for k, v in value.items()})
            else:
                flat[key] = value
        for key, value in flat.items():
            leaf = key.rsplit(".", 1)[-1]
            if isinstance(value, (int, float)) and (leaf.endswith("_ms") or leaf in ("ms", "fps", "ms_per_frame")):
                paper = PAPER_MS.get(stage) if key in ("jaxskel_ms", "ms_per_frame") else None
                lines.append(f"{stage:<10} {key:<16} {value:>10.3f}   {'' if paper is None else f'{paper:.1f} ms'}")
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--stages", nargs="*")
    args = parser.parse_args()
    main(out=None if args.out is None else Path(args.out), quick=args.quick, stages=args.stages)
