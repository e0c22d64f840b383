"""The ``jaxskel`` command turns the package's errors into one line on stderr and exit code 2.

No traceback unless ``--debug`` (given before the subcommand) asks for it; errors that are not the
package's own (bugs) are not swallowed. Every case here fails before any download, rendering or
compilation, so the whole file runs in about a second.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from jaxskel import calib, camera, cli


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, *fragments: str) -> str:
    """Exit code 2 and exactly one stderr line 'jaxskel: error: ...' holding every fragment."""
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("jaxskel: error: "), err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0], f"{fragment!r} not in {lines[0]!r}"
    return lines[0]


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative paths of the commands resolve in the test's folder
    return tmp_path


# ----------------------------------------------------------------------------------------------
# jaxskel run


def test_run_missing_config(capsys):
    code, _, err = run_cli(capsys, "run", "missing.yaml")
    assert_one_line_error(code, err, "missing.yaml: file not found")


def test_run_config_with_an_unknown_key(capsys, in_tmp):
    (in_tmp / "bad.yaml").write_text("name: x\ngrid:\n  voxel_sise: 0.02\n")
    code, _, err = run_cli(capsys, "run", "bad.yaml")
    assert_one_line_error(
        code, err, "bad.yaml:3: key 'grid.voxel_sise': unknown key (known: fallback_shape, shape, voxel_size)"
    )


def test_debug_shows_the_traceback(capsys, in_tmp):
    (in_tmp / "bad.yaml").write_text("name: x\ngrid:\n  voxel_sise: 0.02\n")
    code, _, err = run_cli(capsys, "--debug", "run", "bad.yaml")
    assert code == 2
    assert err.startswith("Traceback (most recent call last):") and "jaxskel.errors.ConfigError" in err, err
    assert err.strip().splitlines()[-1].startswith("jaxskel: error: bad.yaml:3: key 'grid.voxel_sise'")


@pytest.mark.parametrize(
    "text, fragments",
    [
        (
            "grid:\n  voxel_size: -0.01\n",
            ["c.yaml:2: key 'grid.voxel_size': expected a positive number of metres, got -0.01"],
        ),
        ("data:\n  frame_step: fast\n", ["c.yaml:2: key 'data.frame_step': expected an integer, got 'fast'"]),
        ("data: [\n", ["c.yaml:2: invalid YAML"]),  # PyYAML's message spans lines: printed as one
        ("extends: base.yaml\n", ["c.yaml:1: key 'extends': ", "base.yaml: file not found"]),
    ],
)
def test_run_bad_configs(capsys, in_tmp, text, fragments):
    (in_tmp / "c.yaml").write_text(text)
    code, _, err = run_cli(capsys, "run", "c.yaml")
    assert_one_line_error(code, err, *fragments)


def test_run_non_utf8_config(capsys, in_tmp):
    (in_tmp / "c.yaml").write_bytes(b"name: caf\xe9\n")
    code, _, err = run_cli(capsys, "run", "c.yaml")
    assert_one_line_error(code, err, "c.yaml:1: expected UTF-8 text, got the byte 0xe9")


def test_run_bad_override(capsys, in_tmp):
    (in_tmp / "c.yaml").write_text("name: x\n")
    code, _, err = run_cli(capsys, "run", "c.yaml", "--set", "rig.n_cameras=many")
    assert_one_line_error(code, err, "--set rig.n_cameras=many: key 'rig.n_cameras': expected an integer, got 'many'")
    code, _, err = run_cli(capsys, "run", "c.yaml", "--set", "rig.n_cameras")
    assert_one_line_error(code, err, "override 'rig.n_cameras': expected key=value")


def test_run_config_naming_a_missing_cmu_folder(capsys, in_tmp):
    # checked when the run starts (not by the config loader): still named with the config's line
    (in_tmp / "c.yaml").write_text("name: x\ndata:\n  source: cmu\n  cmu_dir: no/such/folder\n  sequences: [13_29]\n")
    code, _, err = run_cli(capsys, "run", "c.yaml", "--out", "out", "--quiet")
    assert_one_line_error(code, err, "c.yaml:4: key 'data.cmu_dir': folder not found: no/such/folder")
    code, _, err = run_cli(capsys, "run", "c.yaml", "--out", "out", "--quiet", "--set", "data.cmu_dir=no/where")
    assert_one_line_error(code, err, "--set data.cmu_dir=no/where: key 'data.cmu_dir': folder not found: no/where")
    assert not (in_tmp / "out").exists()


@pytest.mark.parametrize(
    "files, sets, message",
    [
        (
            {"c.yaml": "name: x\n"},
            ["match.cost=nonsense"],
            "--set match.cost=nonsense: key 'match.cost': expected one of ['abs', 'huber', 'relative', 'squared']",
        ),
        (
            {"c.yaml": "name: x\nmatch: {cots: abs}\n"},
            [],
            "c.yaml:2: key 'match.cots': unknown key (known: arm_anchor, arm_axis, cost, cost_param, gamma, ",
        ),
        ({"c.yaml": ""}, [], "c.yaml: the config is empty"),
        (
            {"base.yaml": "name: b\nscoop:\n  block: 3\n", "c.yaml": "extends: base.yaml\nname: x\n"},
            [],
            "base.yaml:3: key 'scoop.block': expected 1 or 2 (voxels per block side), got 3",
        ),
        (
            {"c.yaml": "name: x\nmethod: paper\nfit:\n  solver: newton\n"},
            [],
            "c.yaml:4: key 'fit.solver': expected one of ('levenberg_marquardt', 'gauss_newton', 'dogleg'), got 'newton'",
        ),
    ],
)
def test_bad_stage_configs_fail_before_any_frame_and_write_nothing(capsys, in_tmp, monkeypatch, files, sets, message):
    from jaxskel import batch

    def no_frame(*args, **kwargs):
        raise AssertionError("a frame was run")

    monkeypatch.setattr(batch, "run_batch", no_frame)
    monkeypatch.setattr(batch, "process_chunk", no_frame)
    for name, text in files.items():
        (in_tmp / name).write_text(text)
    code, _, err = run_cli(capsys, "run", "c.yaml", "--out", "out", "--quiet", *[a for s in sets for a in ("--set", s)])
    assert_one_line_error(code, err, message)
    assert not (in_tmp / "out").exists()  # no run folder, no config.yaml


# ----------------------------------------------------------------------------------------------
# jaxskel estimate


def test_estimate_with_a_missing_rig(capsys):
    code, _, err = run_cli(capsys, "estimate", "--rig", "nowhere", "--silhouettes", "masks", "--out", "out")
    assert_one_line_error(
        code, err, "--rig: expected a rig YAML file or a folder of <camera>/config.xml, got nowhere (not found)"
    )


@pytest.fixture
def tiny_rig(in_tmp):
    """A 2-camera rig YAML of 8 x 6 images and a folder with one all-foreground mask per camera."""
    rig = camera.Rig(
        tuple(
            camera.look_at_camera(c, (0, 0, 1), width=8, height=6, name=n)
            for n, c in (("a", (3, 0, 1)), ("b", (-3, 0, 1)))
        )
    )
    calib.save_rig(rig, in_tmp / "rig.yaml")
    for name in rig.names:
        (in_tmp / "masks" / name).mkdir(parents=True)
        Image.fromarray(np.full((6, 8), 255, np.uint8)).save(in_tmp / "masks" / name / "f0.png")
    return in_tmp


def test_estimate_with_bad_masks(capsys, tiny_rig):
    args = ("estimate", "--rig", "rig.yaml", "--silhouettes", "masks", "--out", "out")
    Image.fromarray(np.full((7, 8), 255, np.uint8)).save(tiny_rig / "masks" / "b" / "f0.png")
    code, _, err = run_cli(capsys, *args)
    assert_one_line_error(code, err, "masks/b/f0.png: expected a 8x6 mask (the rig's image size), got 8x7")
    (tiny_rig / "masks" / "b" / "f0.png").write_bytes(b"")
    code, _, err = run_cli(capsys, *args)
    assert_one_line_error(code, err, "masks/b/f0.png: unreadable image")
    (tiny_rig / "masks" / "b" / "f0.png").unlink()
    code, _, err = run_cli(capsys, *args)
    assert_one_line_error(code, err, "--silhouettes: no mask images matching '*' in masks/b")


def test_estimate_with_a_bad_rig_file(capsys, tiny_rig):
    text = (tiny_rig / "rig.yaml").read_text()
    (tiny_rig / "rig.yaml").write_text(text.replace("width: 8", "width: 8.5", 1))
    code, _, err = run_cli(capsys, "estimate", "--rig", "rig.yaml", "--silhouettes", "masks", "--out", "out")
    line = next(n for n, t in enumerate(text.splitlines(), 1) if "width: 8" in t)
    assert_one_line_error(
        code, err, f"rig.yaml:{line}: cameras[0].width: expected a positive integer number of pixels, got 8.5"
    )


def test_estimate_with_a_bad_height(capsys, tiny_rig):
    code, _, err = run_cli(
        capsys, "estimate", "--rig", "rig.yaml", "--silhouettes", "masks", "--out", "out", "--height", "17.5"
    )
    assert_one_line_error(code, err, "--height: expected a stature in metres between 0.5 and 2.5, got 17.5")


# ----------------------------------------------------------------------------------------------
# jaxskel data, and what is not the package's error


def test_data_cmu_with_a_malformed_trial_name(capsys):
    code, _, err = run_cli(capsys, "data", "cmu", "13-29")  # fails before any network access
    assert_one_line_error(code, err, "trial: expected a CMU trial name such as '13_29', got '13-29'")


def test_data_cmu_into_a_file_is_an_os_error_on_one_line(capsys, in_tmp):
    (in_tmp / "afile").write_text("")
    code, _, err = run_cli(capsys, "data", "cmu", "13_29", "--dir", "afile")  # mkdir fails: no network
    assert_one_line_error(code, err, "afile")
    code, _, err = run_cli(capsys, "--debug", "data", "cmu", "13_29", "--dir", "afile")
    assert code == 2 and "Traceback" in err and err.strip().splitlines()[-1].startswith("jaxskel: error: ")


def test_usage_errors_exit_2_with_argparse_usage(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["estimate", "--rig", "r.yaml"])
    _, err = capsys.readouterr()
    assert info.value.code == 2 and "required" in err and "Traceback" not in err
    with pytest.raises(SystemExit):
        cli.main(["run", "c.yaml", "--debug"])  # --debug belongs before the subcommand
    assert "unrecognized arguments: --debug" in capsys.readouterr().err


def test_other_exceptions_are_not_swallowed(capsys, monkeypatch):
    # a bug is not dressed up as a user error: it propagates with its traceback
    def broken(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(cli, "_cmd_data", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["data", "cmu", "13_29"])
