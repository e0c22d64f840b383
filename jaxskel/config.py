"""Experiment configs: YAML files loaded into typed, frozen dataclasses.

A config may ``extends: other.yaml`` (a path relative to the config's folder); its keys override the
parent's, merged section by section. Unknown keys, wrong types and missing files raise
:class:`~jaxskel.errors.ConfigError` naming the key and the file. ``--set key.sub=value`` overrides
(values parsed as YAML) apply after loading. The resolved config, written beside a run's results,
reproduces the run exactly.
"""

from __future__ import annotations

import copy
import math
import re
import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal

import yaml

from jaxskel.errors import ConfigError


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


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Which frames a run evaluates.

    ``source``: ``builtin`` (the procedural walk) or ``cmu``. ``cmu_dir``: folder with
    ``<subject>/<subject>.asf`` and ``<subject>/<trial>.amc``; null means ``$JAXSKEL_DATA/cmu``.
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
        _check(self, {
            "frame_step": (lambda v: v >= 1, "an integer >= 1"),
            "max_frames": (_optional(lambda v: v >= 1), "an integer >= 1 or null"),
            "builtin_seconds": (_positive, "a positive number of seconds"),
        })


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
        _check(self, {
            "n_cameras": (lambda v: v >= 1, "an integer >= 1"),
            "radius": (_optional(_positive), "a positive number of metres or null"),
            "heights": (_optional(lambda v: len(v) > 0 and all(math.isfinite(h) for h in v)), "a non-empty list of heights in metres or null"),
            "width": (lambda v: v >= 1, "a positive number of pixels"),
            "height": (lambda v: v >= 1, "a positive number of pixels"),
            "fov_deg": (_optional(lambda v: 0 < v < 180), "a field of view in (0, 180) degrees or null"),
        })


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """The fine voxel grid (paper: 96 x 96 x 128 voxels of 15 mm).

    ``fallback_shape``: a larger grid of the same voxels for the frames whose hull the first grid
    cuts (``PipelineOptions.fallback_grid_shape``); null carves on ``shape`` alone.
    """

    shape: tuple[int, int, int] = (96, 96, 128)
    voxel_size: float = 0.015
    fallback_shape: tuple[int, int, int] | None = (128, 128, 144)

    def __post_init__(self):
        _check(self, {
            "shape": (lambda v: all(n >= 1 for n in v), "three positive voxel counts"),
            "voxel_size": (_positive, "a positive number of metres"),
            "fallback_shape": (_optional(lambda v: all(n >= s for n, s in zip(v, self.shape)) and tuple(v) != tuple(self.shape)),
                               "three voxel counts at least those of grid.shape (a larger grid), or null to carve on grid.shape alone"),
        })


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
        _check(self, {
            "boundary_jitter_px": (lambda v: v >= 0, "a number of pixels >= 0"),
            "hole_rate": (lambda v: math.isfinite(v) and v >= 0, "a rate >= 0"),
            "hole_radius_px": (lambda v: v >= 0, "a number of pixels >= 0"),
            "missing_limb_camera": (lambda v: v >= 0, "a camera index >= 0"),
        })


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """One parameter varied across runs of an experiment: ``key`` (dotted) and its ``values``."""

    key: str | None = None
    values: tuple[Any, ...] = ()


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment. ``experiment`` names the runner in ``experiments/`` (``evaluate``,
    ``sweep``). Stage sections (``carve``, ``scoop``, ``prune``, ``match``, ``fit``, ``elbows``) hold the
    keyword arguments of that stage's parameters and are validated against them. ``workers``: local
    worker processes (null: one per core). ``report_timing``: put median stage times in
    metrics.json (the one field that differs between two runs of the same config; set false for
    bit-identical metrics)."""

    name: str = "experiment"
    experiment: Literal["evaluate", "sweep"] = "evaluate"
    data: DataConfig = DataConfig()
    rig: RigConfig = RigConfig()
    grid: GridConfig = GridConfig()
    noise: NoiseConfig = NoiseConfig()
    carve: dict = dataclasses.field(default_factory=dict)
    scoop: dict = dataclasses.field(default_factory=dict)
    match: dict = dataclasses.field(default_factory=dict)
    fit: dict = dataclasses.field(default_factory=dict)
    sweep: SweepConfig = SweepConfig()
    prune: dict = dataclasses.field(default_factory=dict)
    elbows: dict = dataclasses.field(default_factory=dict)
    workers: int | None = None
    report_timing: bool = True

    def __post_init__(self):
        _check(self, {"workers": (_optional(lambda v: v >= 1), "a number of worker processes >= 1 or null")})


# ------------------------------------------------------------------------------------------------
# Loading and validation


class _Loader(yaml.SafeLoader):
    """YAML 1.1 reads ``13_29`` as the integer 1329; CMU trial names need YAML 1.2's numbers (no ``_``)."""


_Loader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag not in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver("tag:yaml.org,2002:int", re.compile(r"^[-+]?(0|[1-9][0-9]*)$"), list("-+0123456789"))
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^(?:[-+]?(?:[0-9][0-9]*)?\.[0-9]*(?:[eE][-+]?[0-9]+)?|[-+]?[0-9]+[eE][-+]?[0-9]+|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"),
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
        raise ConfigError(f"expected UTF-8 text, got the byte 0x{data[err.start]:02x} ({err.reason})", path=path, line=line) from None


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
    """Load ``path`` (following ``extends``), apply ``key=value`` overrides, validate."""
    path = Path(path)
    files: list[Path] = []
    raw = _load_raw(path, seen=(), files=files)
    overridden = []
    for item in overrides:
        key, value = _parse_override(item, path)
        _set_dotted(raw, key, value, path)
        overridden.append(key)
    try:
        return build(ExperimentConfig, raw, path)
    except ConfigError as err:
        if err.key is None or err.line is not None or any(_same_branch(err.key, k) for k in overridden):
            raise
        # Point at the file (this one or one it extends) and line that set the key.
        for file in files:
            line = key_line(file, err.key)
            if line is not None:
                raise ConfigError(err.problem, key=err.key, path=file, line=line) from None
        raise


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
    parent = raw.pop("extends", None)
    if parent is None:
        return raw
    if not isinstance(parent, str):
        raise ConfigError(f"expected a file name, got {parent!r}", key="extends", path=path, line=key_line(path, "extends"))
    if not (path.parent / parent).is_file():
        raise ConfigError(f"{path.parent / parent}: file not found", key="extends",
                          path=path, line=key_line(path, "extends"))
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
        raise ConfigError(f"override value {text!r} is not valid YAML: {err}", key=key, path=path) from None


def _set_dotted(raw: dict, key: str, value: Any, path: Path) -> None:
    node = raw
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"cannot set a sub-key of a non-mapping value {child!r}", key=key, path=path)
        node = child
    node[parts[-1]] = value


def build(cls, raw: Any, path: Path | None, prefix: str = ""):
    """Instantiate dataclass ``cls`` from a mapping, checking keys and types recursively."""
    if not isinstance(raw, dict):
        raise ConfigError(f"expected a mapping for {cls.__name__}, got {type(raw).__name__}", key=prefix.rstrip(".") or None, path=path)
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
    except (TypeError, ValueError) as err:
        raise ConfigError(str(err), key=prefix.rstrip(".") or None, path=path) from None


def _coerce(hint, value, path, key):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return build(hint, value, path, key + ".")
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
    return " or ".join(getattr(a, "__name__", str(a)) for a in args) + (" or null" if type(None) in typing.get_args(hint) else "")


def stage_params(cls, section: dict, path: Path | None, key: str):
    """A stage's parameter dataclass (``ScoopParams``...) from its config section, validated."""
    return build(cls, section, path, key + ".")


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
