"""``jaxskel bench``: every stage beside its peers, in one process, medians after compilation.

Prints a table and writes JSON:
``{"device": ..., "stages": {"render": {...}, "carve": {"jaxskel_ms", "numpy_ms", "batched_ms"},
"scoop": {"jaxskel_ms", "kimimaro_ms", "skimage_ms"}, "match": {"jaxskel_ms", ...}, "fit":
{"jaxskel_ms", ...}, "pipeline": {"ms_per_frame", "fps", "stage_ms"}}}``. ``cpus``: the CPUs the process ran on, which
size JAX's CPU thread pool (``jaxskel --cpus 1 bench`` for one thread, :mod:`jaxskel.threads`).
Scooping, matching and fitting take the carved hulls of real CMU frames when the data are there.
"""

from __future__ import annotations

import importlib
import json
import platform
import time
from pathlib import Path
from typing import Any

from jaxskel.errors import InputError

STAGES = ("render", "carve", "scoop", "match", "fit", "pipeline")
# The paper's §4.5 figures (GTX 280 for carving, one i7 thread for the rest), for the table.
PAPER_MS = {"carve": 10.0, "scoop": 6.0, "fit": 1.0, "pipeline": 1000 / 30}


def _module(stage: str):
    return importlib.import_module(f"jaxskel.bench.{stage}")


def check_stages(stages) -> list[str]:
    """The chosen stages in the table's order (all when none are named); an unknown name is an
    :class:`~jaxskel.errors.InputError` naming it and the valid ones, raised before any work."""
    unknown = [s for s in stages or () if s not in STAGES]
    if unknown:
        raise InputError(
            f"bench --stages: unknown stage{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
            f"(valid: {', '.join(STAGES)})"
        )
    return [s for s in STAGES if not stages or s in stages]


def _inputs(stage: str) -> dict:
    """Stages whose benchmark can take carved hulls of real CMU frames get them when the data are there."""
    from jaxskel import datasets

    cmu = datasets.cmu_dir(required=False)
    if stage in ("scoop", "match", "fit") and cmu is not None and cmu.is_dir():
        return {"source": "cmu"}
    return {}


def main(out: Path | None = None, quick: bool = False, stages=None) -> dict:
    chosen = check_stages(stages)
    import jax

    from jaxskel import threads

    # The CPUs the process may use size XLA's CPU thread pool (``jaxskel --cpus N bench``).
    report: dict[str, Any] = {
        "device": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}",
        "cpus": list(threads.available_cpus()),
        "quick": quick,
        "stages": {},
    }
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
