"""Experiment configs: every shipped config loads; bad keys, types and files name themselves."""

import dataclasses
from pathlib import Path

import pytest
import yaml

from jaxskel.config import ExperimentConfig, dump_config, load_config, to_dict
from jaxskel.errors import ConfigError

CONFIG_DIR = Path(__file__).parents[1] / "configs"
CONFIGS = sorted(CONFIG_DIR.glob("*.yaml"))


def test_configs_exist():
    names = {p.stem for p in CONFIGS}
    assert {"demo", "table1", "paper", "cmu_dev", "runtime", "ablation_cost", "cameras", "noise"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_config_loads(path):
    config = load_config(path)
    assert isinstance(config, ExperimentConfig)
    assert config.name == path.stem


def test_table1_lists_the_nine_sequences_as_strings():
    config = load_config(Path(__file__).parents[1] / "configs" / "table1.yaml")
    assert config.data.sequences == ("01_01", "02_01", "02_05", "03_01", "05_02", "13_17", "13_18", "13_29", "16_11")


def test_extends_and_overrides(tmp_path):
    (tmp_path / "base.yaml").write_text("name: base\ndata: {source: cmu, sequences: [13_29], frame_step: 5}\n")
    (tmp_path / "child.yaml").write_text("extends: base.yaml\nname: child\ndata: {max_frames: 10}\n")
    config = load_config(tmp_path / "child.yaml", ["rig.n_cameras=4", "data.sequences=[02_01, 16_11]"])
    assert config.data.frame_step == 5 and config.data.max_frames == 10
    assert config.rig.n_cameras == 4 and config.data.sequences == ("02_01", "16_11")


def test_resolved_config_round_trips(tmp_path):
    config = load_config(Path(__file__).parents[1] / "configs" / "noise.yaml")
    dump_config(config, tmp_path / "resolved.yaml")
    assert load_config(tmp_path / "resolved.yaml") == config


@pytest.mark.parametrize(
    "text, key",
    [
        ("data: {frame_stp: 5}\n", "data.frame_stp"),
        ("data: {frame_step: five}\n", "data.frame_step"),
        ("grid: {shape: [96, 96]}\n", "grid.shape"),
        ("rig: {n_cameras: true}\n", "rig.n_cameras"),
        ("colour: red\n", "colour"),
    ],
)
def test_bad_keys_and_types_are_named(tmp_path, text, key):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert f"key '{key}'" in str(info.value) and str(path) in str(info.value)


def test_missing_file_is_named(tmp_path):
    (tmp_path / "child.yaml").write_text("extends: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="nowhere.yaml: file not found"):
        load_config(tmp_path / "child.yaml")


# ----------------------------------------------------------------------------------------------
# Typed stage sections: checked as the config loads, one line naming the key and its source


def _error(path, overrides=()) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path, overrides)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_a_bad_value_from_set_names_the_set_and_the_choices(tmp_path):
    (tmp_path / "c.yaml").write_text("name: c\n")
    message = _error(tmp_path / "c.yaml", ["match.cost=nonsense"])
    assert message.startswith(
        "--set match.cost=nonsense: key 'match.cost': expected one of ['abs', 'huber', 'relative', 'squared']"
    ), message
    assert message.endswith("got 'nonsense'")


def test_an_unknown_stage_key_in_a_file_names_the_line_and_the_known_keys(tmp_path):
    (tmp_path / "c.yaml").write_text("name: c\nmatch: {cots: abs}\n")
    message = _error(tmp_path / "c.yaml")
    assert message.startswith(
        f"{tmp_path / 'c.yaml'}:2: key 'match.cots': unknown key (known: arm_anchor, arm_axis, cost, "
    )


def test_an_empty_config_is_an_error(tmp_path):
    for text in ("", "# nothing but a comment\n", "{}\n"):
        (tmp_path / "c.yaml").write_text(text)
        assert _error(tmp_path / "c.yaml").startswith(f"{tmp_path / 'c.yaml'}: the config is empty")


def test_a_bad_value_in_an_extended_file_names_that_file_and_line(tmp_path):
    (tmp_path / "base.yaml").write_text("name: base\nscoop:\n  block: 3\n")
    (tmp_path / "c.yaml").write_text("extends: base.yaml\nname: c\n")
    message = _error(tmp_path / "c.yaml")
    assert message == f"{tmp_path / 'base.yaml'}:3: key 'scoop.block': expected 1 or 2 (voxels per block side), got 3"


@pytest.mark.parametrize(
    "text, key",
    [
        ("fit:\n  solver: newton\n", "fit.solver"),
        ("fit:\n  bone_weight: heavy\n", "fit.bone_weight"),
        ("elbows:\n  reach: -1\n", "elbows.reach"),
        ("chest:\n  slab: [0.3, 0.1]\n", "chest.slab"),
        ("prune:\n  rise_weight: -0.5\n", "prune.rise_weight"),
        ("carve:\n  min_views: 11\n", "carve.min_views"),
        ("template:\n  paths: curved\n", "template.paths"),
        ("method: papr\n", "method"),
    ],
)
def test_bad_stage_values_name_key_and_line(tmp_path, text, key):
    (tmp_path / "c.yaml").write_text("name: c\n" + text)
    message = _error(tmp_path / "c.yaml")
    line = 2 if text.count("\n") == 1 else 3  # the key's line, after "name: c"
    assert message.startswith(f"{tmp_path / 'c.yaml'}:{line}: key '{key}': "), message


def test_a_bad_sweep_value_fails_as_the_config_loads(tmp_path):
    (tmp_path / "c.yaml").write_text(
        "name: c\nexperiment: sweep\nsweep:\n  key: match.cost\n  values: [abs, nonsense]\n"
    )
    assert "key 'sweep.values[1]': match.cost: expected one of" in _error(tmp_path / "c.yaml")
    (tmp_path / "c.yaml").write_text("name: c\nexperiment: sweep\nsweep:\n  key: method\n  values: [default, paper]\n")
    assert _error(tmp_path / "c.yaml").startswith(
        f"{tmp_path / 'c.yaml'}:4: key 'sweep.key': expected a key other than method"
    )


def test_method_paper_gives_the_paper_options_and_explicit_keys_override_them(tmp_path):
    from jaxskel import batch, pipeline

    assert batch.pipeline_options(load_config(CONFIG_DIR / "paper.yaml")) == pipeline.PAPER_OPTIONS
    assert batch.pipeline_options(load_config(CONFIG_DIR / "table1.yaml")) == pipeline.PipelineOptions()
    (tmp_path / "c.yaml").write_text(
        "extends: " + str(CONFIG_DIR / "paper.yaml") + "\nname: c\n"
        "match: {normalize_scale: true}\ngrid: {fallback_shape: [128, 128, 144]}\n"
    )
    options = batch.pipeline_options(load_config(tmp_path / "c.yaml", ["elbows.tolerance=0.05"]))
    assert options.match == dataclasses.replace(pipeline.PAPER_OPTIONS.match, normalize_scale=True)
    assert options.fallback_grid_shape == (128, 128, 144) and options.elbows.tolerance == 0.05
    assert options.scoop == pipeline.PAPER_OPTIONS.scoop and options.fit == pipeline.PAPER_OPTIONS.fit
    # --set method=paper picks the preset too; a child's method overrides its parent's
    assert load_config(CONFIG_DIR / "table1.yaml", ["method=paper"]).template.paths == "bones"
    (tmp_path / "d.yaml").write_text("extends: " + str(CONFIG_DIR / "paper.yaml") + "\nname: d\nmethod: default\n")
    assert batch.pipeline_options(load_config(tmp_path / "d.yaml")) == pipeline.PipelineOptions()


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_resolved_config_loads_back_identical(tmp_path, path):
    config = load_config(path, ["fit.bone_weight=2", "match.gamma=1"])
    dump_config(config, tmp_path / "resolved.yaml")
    again = load_config(tmp_path / "resolved.yaml")
    assert again == config and to_dict(again) == to_dict(config)
    assert type(config.fit.bone_weight) is float and type(config.match.gamma) is float  # plain floats, not ints
    fit_fields = yaml.safe_load((tmp_path / "resolved.yaml").read_text())["fit"]
    assert all(type(v) in (float, int, bool, str) for v in fit_fields.values())


def test_cmu_dev_evaluates_the_development_trials_in_the_data_folder():
    from jaxskel import datasets

    config = load_config(CONFIG_DIR / "cmu_dev.yaml")
    assert Path(config.data.cmu_dir) == datasets.data_root() / "cmu-dev"
    assert config.data.frame_step == 1 and config.data.max_frames is None
    for trial in config.data.sequences:
        subject = trial.split("_")[0]
        assert (Path(config.data.cmu_dir) / subject / f"{trial}.amc").is_file(), trial
