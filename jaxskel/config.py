"""Experiment configs: YAML files loaded into typed, frozen dataclasses.

A config may ``extends: other.yaml`` (a path relative to the config's folder); its keys override the
parent's, merged section by section. ``--set key.sub=value`` overrides (values parsed as YAML) apply
after loading. ``method`` (``default`` or ``paper``, :data:`jaxskel.pipeline.PRESETS`) picks the
preset whose values the stage sections then override. Each stage section is that stage's own
parameter structure (``match``: :class:`jaxskel.match.MatchOptions`...), checked as the config
loads: an unknown key, a wrong type or a bad value raises :class:`~jaxskel.errors.ConfigError`
naming the key, where it came from (``file:line`` or ``--set KEY=VALUE``) and what is expected,
before any frame runs. The resolved config, written beside a run's results, loads back to the same
config and reproduces the run exactly.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import yaml

from jaxskel import fit, fit_init, match, pipeline, rules, scoop
from jaxskel.errors import ConfigError, InputError
from jaxskel.grid import PAPER_SHAPE, PAPER_VOXEL_SIZE


class _FieldError(ConfigError, ValueError):
    """A value of the right type outside its range; :func:`build` adds the section to the key and the file."""

    def __init__(self, field: str, problem: str):
        super().__init__(problem, key=field)
        self.field = field

    def __reduce__(self):
        return type(self), (self.field, self.problem)


def _check(config, rules: dict) -> None:
    """Raise :class:`_FieldError` for the first field whose value fails its (test, expected) rule."""
    for field, (test, expected) in rules.items():
        value = getattr(config, field)
        if not test(value):
            raise _FieldError(field, f"expected {expected}, got {value!r}")


def _positive(value) -> bool:
    return math.isfinite(value) and value > 0


def _optional(test):
    return lambda value: value is None or test(value)


DATA_ROOT_VARIABLES = ("$JAXSKEL_DATA", "${JAXSKEL_DATA}")


def _in_data_root(path: str | None) -> str | None:
    """``path`` with a leading ``$JAXSKEL_DATA`` replaced by the data folder."""
    for variable in DATA_ROOT_VARIABLES:
        if path is not None and (path == variable or path.startswith(variable + "/")):
            from jaxskel import datasets

            try:
                root = datasets.data_root()
            except InputError as err:
                raise _FieldError("cmu_dir", str(err)) from None
            return str(root) + path[len(variable) :]
    return path


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Which frames a run evaluates.

    ``source``: ``builtin`` (the procedural walk) or ``cmu``. ``cmu_dir``: folder with
    ``<subject>/<subject>.asf`` and ``<subject>/<trial>.amc``; null means ``$JAXSKEL_DATA/cmu``, and
    a path that starts with ``$JAXSKEL_DATA`` starts in the data folder (:func:`jaxskel.datasets.data_root`,
    which looks beside the checkout when the variable is not set).
    ``sequences``: trial names such as ``13_29``. ``frame_step``: evaluate every k-th frame.
    ``max_frames``: at most this many evaluated frames per sequence (null: all).
    """

    source: Literal["builtin", "cmu"] = "builtin"
    cmu_dir: str | None = None
    sequences: tuple[str, ...] = ()
    frame_step: int = 1
    max_frames: int | None = None
    builtin_seconds: float = 4.0

    def __post_init__(self):
        object.__setattr__(self, "cmu_dir", _in_data_root(self.cmu_dir))
        _check(
            self,
            {
                "frame_step": (lambda v: v >= 1, "an integer >= 1"),
                "max_frames": (_optional(lambda v: v >= 1), "an integer >= 1 or null"),
                "builtin_seconds": (_positive, "a positive number of seconds"),
            },
        )


@dataclasses.dataclass(frozen=True)
class RigConfig:
    """The camera rig: a rig YAML ``file``, or a generated ring of ``n_cameras`` (see ``camera.ring_rig``).

    The ring is centred on each sequence's mean root position so that the subject stays in view.
    """

    file: str | None = None
    n_cameras: int = 10
    radius: float | None = None
    heights: tuple[float, ...] | None = None
    width: int = 640
    height: int = 480
    fov_deg: float | None = None

    def __post_init__(self):
        _check(
            self,
            {
                "n_cameras": (lambda v: v >= 1, "an integer >= 1"),
                "radius": (_optional(_positive), "a positive number of metres or null"),
                "heights": (
                    _optional(lambda v: len(v) > 0 and all(math.isfinite(h) for h in v)),
                    "a non-empty list of heights in metres or null",
                ),
                "width": (lambda v: v >= 1, "a positive number of pixels"),
                "height": (lambda v: v >= 1, "a positive number of pixels"),
                "fov_deg": (_optional(lambda v: 0 < v < 180), "a field of view in (0, 180) degrees or null"),
            },
        )


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """The fine voxel grid (paper: 96 x 96 x 128 voxels of 15 mm).

    ``fallback_shape``: a larger grid of the same voxels for the frames whose hull the first grid
    cuts (``PipelineOptions.fallback_grid_shape``, :func:`jaxskel.rules.recarve_if_cut`); null
    carves on ``shape`` alone (the paper's method).
    """

    shape: tuple[int, int, int] = PAPER_SHAPE
    voxel_size: float = PAPER_VOXEL_SIZE
    fallback_shape: tuple[int, int, int] | None = rules.FALLBACK_GRID_SHAPE

    def __post_init__(self):
        _check(
            self,
            {
                "shape": (lambda v: all(n >= 1 for n in v), "three positive voxel counts"),
                "voxel_size": (_positive, "a positive number of metres"),
                "fallback_shape": (
                    _optional(lambda v: all(n >= s for n, s in zip(v, self.shape)) and tuple(v) != tuple(self.shape)),
                    "three voxel counts at least those of grid.shape (a larger grid), or null to carve on grid.shape alone",
                ),
            },
        )


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """Silhouette corruption applied before carving (``noise.yaml``); all off by default.

    ``boundary_jitter_px``: silhouette boundary moved in or out by up to this many pixels (random
    morphological erosion/dilation per camera). ``hole_rate``: expected number of circular holes of
    radius ``hole_radius_px`` per camera. ``missing_limb``: a limb (``HandL``, ``FootR``...) erased
    from the silhouette of camera ``missing_limb_camera``. ``seed``: random seed (runs repeat exactly).
    """

    boundary_jitter_px: int = 0
    hole_rate: float = 0.0
    hole_radius_px: int = 3
    missing_limb: str | None = None
    missing_limb_camera: int = 0
    seed: int = 0

    def __post_init__(self):
        _check(
            self,
            {
                "boundary_jitter_px": (lambda v: v >= 0, "a number of pixels >= 0"),
                "hole_rate": (lambda v: math.isfinite(v) and v >= 0, "a rate >= 0"),
                "hole_radius_px": (lambda v: v >= 0, "a number of pixels >= 0"),
                "missing_limb_camera": (lambda v: v >= 0, "a camera index >= 0"),
            },
        )


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """One parameter varied across runs of an experiment: ``key`` (dotted) and its ``values``."""

    key: str | None = None
    values: tuple[Any, ...] = ()


#: The stage sections of a config: the :class:`jaxskel.pipeline.PipelineOptions` field each sets.
STAGE_SECTIONS = ("carve", "scoop", "prune", "match", "template", "chest", "fit_init", "fit", "elbows")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment. ``experiment`` names the runner (``evaluate``, ``sweep``). ``method``
    (``default`` or ``paper``): the preset of :data:`jaxskel.pipeline.PRESETS` that the stage
    sections start from. The stage sections (:data:`STAGE_SECTIONS`) are the fields of
    :class:`jaxskel.pipeline.PipelineOptions` of the same names. ``workers``: local worker
    processes (null: one per core). ``report_timing``: put median stage times in metrics.json (the
    one field that differs between two runs of the same config; set false for bit-identical
    metrics)."""

    name: str = "experiment"
    experiment: Literal["evaluate", "sweep"] = "evaluate"
    method: Literal["default", "paper"] = "default"
    data: DataConfig = DataConfig()
    rig: RigConfig = RigConfig()
    grid: GridConfig = GridConfig()
    noise: NoiseConfig = NoiseConfig()
    carve: pipeline.CarveParams = pipeline.CarveParams()
    scoop: scoop.ScoopParams = scoop.ScoopParams()
    prune: pipeline.PruneParams = pipeline.PruneParams()
    match: match.MatchOptions = match.MatchOptions()
    template: pipeline.TemplateParams = pipeline.TemplateParams()
    chest: rules.ChestParams = rules.ChestParams()
    fit_init: fit_init.InitParams = fit_init.InitParams()
    fit: fit.FitParams = fit.FitParams()
    elbows: rules.ElbowParams = rules.ElbowParams()
    sweep: SweepConfig = SweepConfig()
    workers: int | None = None
    report_timing: bool = True

    def __post_init__(self):
        _check(self, {"workers": (_optional(lambda v: v >= 1), "a number of worker processes >= 1 or null")})
        if self.rig.file is None and self.carve.min_views > self.rig.n_cameras:
            raise _FieldError(
                "carve.min_views",
                f"expected at most rig.n_cameras = {self.rig.n_cameras} "
                f"(the cameras that can see a voxel), got {self.carve.min_views}",
            )
        if self.data.source == "cmu" and not self.data.sequences:
            raise _FieldError("data.sequences", "expected at least one sequence for source 'cmu'")


def method_sections(method: str) -> dict:
    """The raw config sections (plain data) of the preset ``method``: what a config's own keys override."""
    options = pipeline.PRESETS[method]
    sections = {name: to_dict(getattr(options, name)) for name in STAGE_SECTIONS}
    fallback = options.fallback_grid_shape
    sections["grid"] = {"fallback_shape": None if fallback is None else list(fallback)}
    return sections


# ------------------------------------------------------------------------------------------------
# Loading and validation


class _Loader(yaml.SafeLoader):
    """YAML 1.1 reads ``13_29`` as the integer 1329; CMU trial names need YAML 1.2's numbers (no ``_``)."""


_Loader.yaml_implicit_resolvers = {
    first: [
        (tag, regexp) for tag, regexp in resolvers if tag not in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")
    ]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver("tag:yaml.org,2002:int", re.compile(r"^[-+]?(0|[1-9][0-9]*)$"), list("-+0123456789"))
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"^(?:[-+]?(?:[0-9][0-9]*)?\.[0-9]*(?:[eE][-+]?[0-9]+)?|[-+]?[0-9]+[eE][-+]?[0-9]+|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
    ),
    list("-+0123456789."),
)


def _yaml_load(text: str):
    return yaml.load(text, Loader=_Loader)


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"cannot read the file ({err.strerror})", path=path) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise ConfigError(
            f"expected UTF-8 text, got the byte 0x{data[err.start]:02x} ({err.reason})", path=path, line=line
        ) from None


def _yaml_load_file(path: Path):
    """The YAML document of ``path`` ({} when empty); a syntax error names its line in one line of text."""
    try:
        raw = _yaml_load(_read_text(path))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        problem = " ".join(str(getattr(err, "problem", None) or err).split())
        context = getattr(err, "context", None)
        problem = problem if not context else f"{' '.join(str(context).split())}: {problem}"
        raise ConfigError(f"invalid YAML: {problem}", path=path, line=None if mark is None else mark.line + 1) from None
    return {} if raw is None else raw


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """Load ``path`` (following ``extends``), apply ``key=value`` overrides, start the stage sections
    from the preset of ``method`` and check everything, the sweep's values included."""
    path = Path(path)
    files: list[Path] = []
    raw = _load_raw(path, seen=(), files=files)
    sets: list[tuple[str, str]] = []
    for item in overrides:
        key, value = _parse_override(item, path)
        _set_dotted(raw, key, value, item)
        sets.append((key, item))
    try:
        config = build(ExperimentConfig, with_method(raw), path)
        _check_sweep(config)
        return config
    except ConfigError as err:
        raise locate(err, files, sets) from None


def with_method(raw: dict) -> dict:
    """``raw`` over the sections of its ``method``'s preset (an unknown method is left to :func:`build`)."""
    method = raw.get("method", "default")
    if not isinstance(method, str) or method not in pipeline.PRESETS:
        return raw
    return _merge(method_sections(method), raw)


def locate(err: ConfigError, files: Sequence[Path], sets: Sequence[tuple[str, str]] = ()) -> ConfigError:
    """``err`` naming where its key came from: the last ``--set`` on its branch, else the first of
    ``files`` (the config, then those it extends) that sets it, with the line."""
    if err.key is None or err.line is not None or (err.path or "").startswith("--set "):
        return err
    for key, item in reversed(list(sets)):
        if _same_branch(err.key, key):
            return ConfigError(err.problem, key=err.key, path=f"--set {item}")
    for file in files:
        line = key_line(Path(file), err.key)
        if line is not None:
            return ConfigError(err.problem, key=err.key, path=file, line=line)
    return err


def locate_in_config(err: ConfigError, path: str | Path, overrides=()) -> ConfigError:
    """:func:`locate` for an error met while running the config ``path`` with ``overrides`` (a
    folder or file a key names that does not exist): the config itself where no file sets the key."""
    files: list[Path] = []
    try:
        _load_raw(Path(path), seen=(), files=files)
    except ConfigError:
        pass
    sets = [(item.split("=", 1)[0].strip(), item) for item in overrides if "=" in item]
    located = locate(err, files or [Path(path)], sets)
    return located if located.path is not None else ConfigError(err.problem, key=err.key, path=path)


def _check_sweep(config: ExperimentConfig) -> None:
    """Every value of the sweep gives a valid config (so a bad one fails before the first run)."""
    key, values = config.sweep.key, config.sweep.values
    if not key:
        return
    if key == "method":  # a sweep's runs hold every section explicitly: the method would change no value
        raise ConfigError(
            "expected a key other than method (its presets apply as a config loads): run a config "
            "with method: paper beside one with method: default",
            key="sweep.key",
        )
    for i, value in enumerate(values):
        raw = to_dict(config)
        raw.pop("sweep")
        node = raw
        *parents, last = key.split(".")
        for part in parents:
            node = node.setdefault(part, {}) if isinstance(node, dict) else None
        if not isinstance(node, dict):
            raise ConfigError("cannot set a sub-key of a non-mapping value", key="sweep.key")
        node[last] = (
            {**node.get(last, {}), **value} if isinstance(value, dict) and isinstance(node.get(last), dict) else value
        )
        try:
            build(ExperimentConfig, raw, None)
        except ConfigError as err:
            raise ConfigError(f"{err.key}: {err.problem}", key=f"sweep.values[{i}]") from None


def _same_branch(a: str, b: str) -> bool:
    """Whether dotted keys ``a`` and ``b`` are one and the same or one lies inside the other."""
    a, b = re.sub(r"\[\d+\]", "", a), re.sub(r"\[\d+\]", "", b)
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


def key_line(path: Path, key: str) -> int | None:
    """1-based line of dotted ``key`` (``grid.shape[1]``) in the YAML file ``path``; None when absent."""
    try:
        node = yaml.compose(path.read_text(), Loader=_Loader)
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
    line = None
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", key):
        if part.startswith("[") and isinstance(node, yaml.SequenceNode) and int(part[1:-1]) < len(node.value):
            node = node.value[int(part[1:-1])]
            line = node.start_mark.line + 1
        elif isinstance(node, yaml.MappingNode):
            match = [(k, v) for k, v in node.value if isinstance(k, yaml.ScalarNode) and k.value == part]
            if not match:
                return None
            k, node = match[-1]
            line = k.start_mark.line + 1
        else:
            return None
    return line


def _load_raw(path: Path, seen: tuple[Path, ...], files: list[Path]) -> dict:
    if not path.is_file():
        raise ConfigError("file not found", path=path)
    if path.resolve() in seen:
        raise ConfigError("extends forms a cycle", key="extends", path=path)
    files.append(path)
    raw = _yaml_load_file(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"expected a mapping at the top level, got {type(raw).__name__}", path=path)
    if not raw:
        raise ConfigError(
            "the config is empty: expected at least a name (and extends: another config, or sections)", path=path
        )
    parent = raw.pop("extends", None)
    if parent is None:
        return raw
    if not isinstance(parent, str):
        raise ConfigError(
            f"expected a file name, got {parent!r}", key="extends", path=path, line=key_line(path, "extends")
        )
    if not (path.parent / parent).is_file():
        raise ConfigError(
            f"{path.parent / parent}: file not found", key="extends", path=path, line=key_line(path, "extends")
        )
    base = _load_raw(path.parent / parent, seen + (path.resolve(),), files)
    return _merge(base, raw)


def _merge(base: dict, override: dict) -> dict:
    merged = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def _parse_override(item: str, path: Path) -> tuple[str, Any]:
    if "=" not in item:
        raise ConfigError(f"override {item!r}: expected key=value", path=path)
    key, text = item.split("=", 1)
    try:
        return key.strip(), _yaml_load(text)
    except yaml.YAMLError as err:
        problem = " ".join(str(getattr(err, "problem", None) or err).split())
        raise ConfigError(f"not valid YAML: {problem}", key=key.strip(), path=f"--set {item}") from None


def _set_dotted(raw: dict, key: str, value: Any, item: str) -> None:
    node = raw
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"cannot set a sub-key of a non-mapping value {child!r}", key=key, path=f"--set {item}")
        node = child
    node[parts[-1]] = value


def build(cls, raw: Any, path: Path | None, prefix: str = ""):
    """Instantiate dataclass ``cls`` from a mapping, checking keys and types recursively."""
    if not isinstance(raw, dict):
        raise ConfigError(
            f"expected a mapping for {cls.__name__}, got {type(raw).__name__}",
            key=prefix.rstrip(".") or None,
            path=path,
        )
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        key = f"{prefix}{unknown[0]}"
        raise ConfigError(f"unknown key (known: {', '.join(sorted(fields))})", key=key, path=path)
    kwargs = {}
    for name, value in raw.items():
        kwargs[name] = _coerce(hints[name], value, path, f"{prefix}{name}")
    try:
        return cls(**kwargs)
    except _FieldError as err:
        raise ConfigError(err.problem, key=f"{prefix}{err.field}", path=path) from None
    except InputError as err:
        field, problem = _failing_field(cls, kwargs, err)
        raise ConfigError(problem, key=f"{prefix}{field}" if field else prefix.rstrip(".") or None, path=path) from None
    except (TypeError, ValueError) as err:
        raise ConfigError(str(err), key=prefix.rstrip(".") or None, path=path) from None


def _failing_field(cls, kwargs: dict, err: InputError) -> tuple[str | None, str]:
    """(field, problem) of a parameter class's InputError: the field its message starts with
    (``Class.field: ...`` or ``field: ...``), else the first keyword that fails on its own."""
    message = " ".join(str(err).split())
    found = re.match(r"^(?:[A-Za-z_]\w*\.)?([A-Za-z_]\w*): (.*)$", message)
    if found and found.group(1) in kwargs:
        return found.group(1), found.group(2)
    for name, value in kwargs.items():
        try:
            cls(**{name: value})
        except InputError:
            return name, found.group(2) if found else message
    return None, message


def _is_number_union(args) -> bool:
    """A field typed as a number or an array (FitParams' traced floats): the config holds a float."""
    return float in args and any(getattr(a, "__module__", "").startswith("jaxtyping") for a in args)


def _coerce(hint, value, path, key):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return build(hint, value, path, key + ".")
    if origin in (typing.Union, types.UnionType) and _is_number_union(args):
        return _coerce(float, value, path, key)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, path, key)
            except ConfigError as err:
                errors.append(err.problem)
        raise ConfigError(f"expected {_describe(hint)}, got {value!r}", key=key, path=path)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"expected one of {list(args)}, got {value!r}", key=key, path=path)
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {value!r}", key=key, path=path)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, path, f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"expected a list of {len(args)} values, got {len(value)}", key=key, path=path)
        return tuple(_coerce(a, v, path, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"expected a mapping, got {value!r}", key=key, path=path)
        return dict(value)
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}", key=key, path=path)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r}", key=key, path=path)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {value!r}", key=key, path=path)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r}", key=key, path=path)
        return value
    raise ConfigError(f"unsupported type {hint!r}", key=key, path=path)


def _describe(hint) -> str:
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return " or ".join(getattr(a, "__name__", str(a)) for a in args) + (
        " or null" if type(None) in typing.get_args(hint) else ""
    )


def to_dict(config) -> dict:
    """Plain data (lists, dicts, scalars) of a config, for the resolved-config YAML."""

    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(config)


def dump_config(config: ExperimentConfig, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(to_dict(config), sort_keys=False))
