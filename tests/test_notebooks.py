"""The notebooks: stored without outputs, and each runs top to bottom (on a small subset of the data).

Execution uses nbclient with a kernel spec written into a temporary folder whose command is this
interpreter (``sys.executable -m ipykernel_launcher``), so the kernel sees the same environment as the
tests wherever they run (a fresh CI venv, a developer's machine with other kernels installed).
Parameters are injected the papermill way: a cell tagged ``injected-parameters`` right after the
cell tagged ``parameters``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import nbformat
import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
ABLATION = NOTEBOOKS / "01_matching_cost_ablation.ipynb"

#: Seconds any one cell may run: the slowest (the graphs, with JAX compiling the carver) takes
#: ~30 s on a loaded 2-core machine for the subset below; generous so that CI's slower machines pass.
CELL_TIMEOUT_S = 600

KERNEL_NAME = "jaxskel-test-python"


def _notebooks() -> list[Path]:
    return sorted(NOTEBOOKS.glob("*.ipynb"))


def _parameters_index(nb) -> int:
    tagged = [i for i, cell in enumerate(nb.cells) if "parameters" in cell.get("metadata", {}).get("tags", [])]
    assert len(tagged) == 1, f"expected exactly one cell tagged 'parameters', found {len(tagged)}"
    return tagged[0]


def inject_parameters(nb, **values) -> None:
    """Insert, after the ``parameters`` cell, a cell assigning ``values`` (papermill's convention)."""
    source = "# Parameters injected by the test\n" + "".join(f"{k} = {v!r}\n" for k, v in values.items())
    cell = nbformat.v4.new_code_cell(source, id="injected-parameters")
    cell.metadata["tags"] = ["injected-parameters"]
    nb.cells.insert(_parameters_index(nb) + 1, cell)


def execute(nb, tmp_path: Path, cwd: Path):
    """Run every cell of ``nb`` in a fresh kernel of this interpreter; raises on the first error."""
    import ipykernel.kernelspec
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager
    from nbclient import NotebookClient

    prefix = tmp_path / "kernel"
    ipykernel.kernelspec.install(kernel_name=KERNEL_NAME, prefix=str(prefix))
    specs = KernelSpecManager(kernel_dirs=[str(prefix / "share" / "jupyter" / "kernels")])
    assert specs.get_kernel_spec(KERNEL_NAME).argv[0] == sys.executable
    km = KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=specs)
    client = NotebookClient(
        nb, km=km, timeout=CELL_TIMEOUT_S, kernel_name=KERNEL_NAME, resources={"metadata": {"path": str(cwd)}}
    )
    return client.execute()


def _text_outputs(cell) -> str:
    parts = []
    for out in cell.get("outputs", []):
        if out.get("output_type") == "stream":
            parts.append(out.get("text", ""))
        elif "data" in out:
            parts.append(out["data"].get("text/plain", ""))
    return "".join(parts)


@pytest.mark.parametrize("path", _notebooks(), ids=lambda p: p.name)
def test_notebook_is_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{path.name}: cell {i} has stored outputs"
            assert cell.execution_count is None, f"{path.name}: cell {i} has an execution count"
            assert "execution" not in cell.metadata, f"{path.name}: cell {i} has execution timings"
        assert "attachments" not in cell or not cell.attachments, f"{path.name}: cell {i} has attachments"


def test_ablation_notebook_has_parameters_cell():
    nb = nbformat.read(ABLATION, as_version=4)
    source = nb.cells[_parameters_index(nb)].source
    for name in ("CMU_DIR", "SEQUENCES", "FRAME_STEP", "MAX_FRAMES", "OUT_JSON"):
        assert f"\n{name} = " in "\n" + source, f"parameter {name} missing from the parameters cell"


@pytest.mark.data
@pytest.mark.slow
def test_ablation_notebook_runs_on_a_subset(cmu_dir, tmp_path, monkeypatch):
    # A non-interactive MPLBACKEND (Agg) in the environment would stop the kernel's inline figures.
    monkeypatch.delenv("MPLBACKEND", raising=False)
    sequences = ["02_01", "16_11"]  # two subjects, short trials
    frames_per_sequence = 3
    out_json = tmp_path / "results.json"
    nb = nbformat.read(ABLATION, as_version=4)
    inject_parameters(
        nb,
        CMU_DIR=str(cmu_dir),
        SEQUENCES=sequences,
        FRAME_STEP=60,
        MAX_FRAMES=frames_per_sequence,
        OUT_JSON=str(out_json),
    )
    executed = execute(nb, tmp_path, NOTEBOOKS)

    errors = [out for cell in executed.cells for out in cell.get("outputs", []) if out.get("output_type") == "error"]
    assert not errors, errors
    results = json.loads(out_json.read_text())
    costs = results["costs"]
    reference = results["parameters"]["reference"]
    assert reference in costs and len(costs) >= 6
    # Every cost is scored on the same frames: all of them, in every sequence.
    for name, res in costs.items():
        assert set(res["sequences"]) == set(sequences), name
        for seq, r in res["sequences"].items():
            assert r["frames"] == frames_per_sequence, (name, seq)
        total = res["total"]
        assert total["frames"] == frames_per_sequence * len(sequences)
        assert total["correct_lr"] == sum(r["correct_lr"] for r in res["sequences"].values())
        assert total["share_lr"] == pytest.approx(total["correct_lr"] / total["frames"])
        # Right with left/right implies right ignoring them; a frame right with L/R is reachable.
        assert 0 <= total["correct_lr"] <= total["correct_any_side"] <= total["frames"]
        assert total["correct_lr"] <= total["reachable"]
        assert res["match_ms_median"] is not None and res["match_ms_median"] > 0
        # Reachability is a property of the graphs, the same for every cost.
        assert total["reachable"] == costs[reference]["total"]["reachable"]
        vs = res["vs_reference"]
        assert vs["wins"] - vs["losses"] == total["correct_lr"] - costs[reference]["total"]["correct_lr"]
    # Rendered silhouettes of a walking subject: the paper's cost gets some frame right.
    assert costs[reference]["total"]["correct_any_side"] >= 1

    by_id = {cell.get("id"): cell for cell in executed.cells}
    table = _text_outputs(by_id["results"])
    for name in costs:
        assert name in table, f"cost {name!r} missing from the printed table"
    for plot in ("bars", "heatmap"):
        assert any("image/png" in out.get("data", {}) for out in by_id[plot].outputs), f"cell {plot} drew no figure"
    assert any("text/markdown" in out.get("data", {}) for out in by_id["discussion"].outputs)
