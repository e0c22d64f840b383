"""A plain (non-editable) install of the package runs ``jaxskel run`` and ``jaxskel bench`` outside
the checkout: nothing the commands need lives beside the package."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _site_packages(python: Path) -> str:
    code = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    return subprocess.run([str(python), "-c", code], check=True, capture_output=True, text=True).stdout.strip()


@pytest.mark.slow
def test_non_editable_install_runs_a_config_and_the_bench(tmp_path):
    # The package's sources only (a copy, so that the build writes nothing into the checkout).
    source = tmp_path / "source"
    shutil.copytree(REPO / "jaxskel", source / "jaxskel", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    # A fresh environment that borrows this one's dependencies (a path, not a site folder: this
    # environment's .pth files, the editable install's among them, are not read there).
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    Path(_site_packages(python), "borrowed_dependencies.pth").write_text(_site_packages(Path(sys.executable)) + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "JAXSKEL_CHUNK_FRAMES")}
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", str(source)],
        check=True,
        env=env,
        cwd=tmp_path,
    )
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = subprocess.run(
        [str(python), "-c", "import jaxskel; print(jaxskel.__file__)"],
        check=True,
        env=env,
        cwd=work,
        capture_output=True,
        text=True,
    ).stdout
    assert Path(where).resolve().is_relative_to(venv.resolve()), where
    jaxskel = str(venv / "bin" / "jaxskel")
    run = subprocess.run(
        [
            jaxskel,
            "run",
            str(REPO / "configs" / "demo.yaml"),
            "--set",
            "data.builtin_seconds=1",
            "--set",
            "data.frame_step=10",
            "--workers",
            "1",
            "--quiet",
            "--out",
            str(work / "run"),
        ],
        env=env,
        cwd=work,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert (work / "run" / "metrics.json").is_file() and (work / "run" / "frames" / "builtin.csv").is_file()
    bench = subprocess.run(
        [jaxskel, "bench", "--quick", "--stages", "render", "--out", str(work / "bench.json")],
        env=env,
        cwd=work,
        capture_output=True,
        text=True,
    )
    assert bench.returncode == 0, bench.stderr
    assert '"render"' in (work / "bench.json").read_text()
    bogus = subprocess.run([jaxskel, "bench", "--stages", "bogus"], env=env, cwd=work, capture_output=True, text=True)
    assert (
        bogus.returncode == 2
        and bogus.stderr.count("\n") == 1
        and "'bogus'" in bogus.stderr
        and "render" in bogus.stderr
    )
