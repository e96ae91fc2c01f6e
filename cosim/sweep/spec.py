"""The sweep specification (TOML): the system to start from, the factors, the metrics.

A spec names a system description and the start values to vary.  Grid factors are
crossed; every grid point then meets the same ``samples`` random draws, so that the
levels of a grid factor (e.g. rho) are compared on the same plants (common random
numbers).  Run ``r`` is grid point ``r // samples`` and draw ``r % samples``.

The format (every key is checked; a problem is a :class:`~cosim.master.errors.ConfigError`
naming the file, the key and the rule)::

    [sweep]
    system = "paper.toml"        # relative to this file; default: the paper's system
    samples = 200                # random draws per grid point (>= 1)
    seed = 20261215              # integer >= 0
    settle_time = 5.0            # s; max |e| is taken from here on
    metrics = ["ise", "max_abs_error_after_settle", "rms_error", "peak_abs_u"]
    keep_traces = false          # write traces/run_NNNNN.npz for every run
    group_by = "controller.rho"  # the grid factor of the per-group tables; default: the first

    [experiment]                 # optional: stop_time, step_size, output_interval (s)
    stop_time = 20.0

    [grid]
    "controller.rho" = [0.04, 0.08, 0.12]

    [random]
    "plant.m0" = { relative = 0.30 }                      # uniform in start * (1 -+ 0.30)
    "plant.disturbance_scale" = { uniform = [0.0, 2.0] }
    "plant.q2_0" = { normal = [0.0, 0.1], clip = [-0.3, 0.3] }   # mean, std; clip optional
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..master.description import SystemDescription
from ..master.errors import ConfigError, did_you_mean
from ..master.model_info import parse_value

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

__all__ = ["METRICS", "METRIC_UNITS", "GridFactor", "RandomFactor", "SweepSpec", "RunPoint",
           "load_sweep_spec", "sweep_spec_from_dict", "find_sweep_spec", "draw_random_values"]

#: metric name -> unit (the metrics of ``rnfc-cosim paper``, cosim.experiments.metrics)
METRIC_UNITS = {"ise": "rad2 s", "max_abs_error_after_settle": "rad", "rms_error": "rad",
                "peak_abs_u": "N"}
METRICS = tuple(METRIC_UNITS)

_TOP_KEYS = ("sweep", "experiment", "grid", "random")
_SWEEP_KEYS = ("system", "samples", "seed", "settle_time", "metrics", "keep_traces", "group_by")
_EXPERIMENT_KEYS = ("stop_time", "step_size", "output_interval")
_DISTRIBUTIONS = ("uniform", "normal", "relative")
_RANDOM_KEYS = _DISTRIBUTIONS + ("clip",)


@dataclass(frozen=True)
class GridFactor:
    """A start value taking each of a list of values (crossed with the other grid factors).

    Parameters
    ----------
    name : str
        ``instance.variable``.
    values : tuple
        The values, in order (numbers, booleans or strings parsed by the variable's type).
    """

    name: str
    values: tuple


@dataclass(frozen=True)
class RandomFactor:
    """A start value drawn per sample.

    Parameters
    ----------
    name : str
        ``instance.variable`` (a Real).
    distribution : {"uniform", "normal", "relative"}
        ``uniform``: in [low, high]; ``normal``: mean, standard deviation, then clipped to
        `clip` if given; ``relative``: uniform in ``start * (1 - fraction, 1 + fraction)``.
    low, high : float
        Bounds of the uniform draw (for ``relative``: resolved from the start value).
    mean, std : float
        Of the normal draw.
    fraction : float
        Of the relative draw, in (0, 1].
    clip : tuple of float or None
        ``(low, high)`` applied to a normal draw.
    """

    name: str
    distribution: str
    low: float = math.nan
    high: float = math.nan
    mean: float = math.nan
    std: float = math.nan
    fraction: float = math.nan
    clip: tuple[float, float] | None = None

    def describe(self) -> str:
        if self.distribution == "normal":
            text = f"normal(mean {self.mean:g}, std {self.std:g})"
            return text + (f" clipped to [{self.clip[0]:g}, {self.clip[1]:g}]" if self.clip else "")
        if self.distribution == "relative":
            return f"uniform within +-{100 * self.fraction:g} % ([{self.low:g}, {self.high:g}])"
        return f"uniform in [{self.low:g}, {self.high:g}]"


@dataclass(frozen=True)
class RunPoint:
    """One run of the sweep: its index and the start values it sets.

    Attributes
    ----------
    run : int
        0-based index; grid point ``run // samples``, draw ``run % samples``.
    values : tuple of (str, value)
        ``("instance.variable", value)`` for every factor, grid factors first.
    """

    run: int
    values: tuple[tuple[str, Any], ...]

    def as_dict(self) -> dict[str, Any]:
        return dict(self.values)


@dataclass(frozen=True)
class SweepSpec:
    """A checked sweep specification (see the module docstring for the file format).

    Attributes
    ----------
    system_path : Path or None
        The system description; None: the paper's (``experiments/paper.toml``).
    samples : int
        Random draws per grid point.
    seed : int
    settle_time : float
        s.
    metrics : tuple of str
        Of :data:`METRICS`.
    keep_traces : bool
    group_by : str or None
        The grid factor of the per-group tables and figures (None: no grid).
    experiment : tuple of (str, float)
        Overrides of the system's stop_time, step_size, output_interval.
    grid : tuple of GridFactor
    random : tuple of RandomFactor
        With ``relative`` bounds still unresolved (see :meth:`resolved`).
    source : str or None
        The spec file, for messages.
    raw : dict
        The parsed TOML (recorded in sweep.json).
    """

    system_path: Path | None
    samples: int
    seed: int
    settle_time: float
    metrics: tuple[str, ...]
    keep_traces: bool
    group_by: str | None
    experiment: tuple[tuple[str, float], ...]
    grid: tuple[GridFactor, ...]
    random: tuple[RandomFactor, ...]
    source: str | None = None
    raw: dict = field(default_factory=dict, compare=False)

    # -- derived ---------------------------------------------------------------------------
    @property
    def factor_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.grid) + tuple(f.name for f in self.random)

    @property
    def grid_points(self) -> int:
        return math.prod(len(f.values) for f in self.grid) if self.grid else 1

    @property
    def run_count(self) -> int:
        return self.grid_points * self.samples

    def with_samples(self, samples: int) -> "SweepSpec":
        """A copy with `samples` draws per grid point (the ``--samples`` option)."""
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise ConfigError(f"must be an integer >= 1, got {samples!r}", key="--samples")
        import dataclasses

        return dataclasses.replace(self, samples=samples)

    def resolved(self, system: SystemDescription) -> "SweepSpec":
        """Check every factor against `system` and resolve relative bounds from its start values.

        Raises
        ------
        ConfigError
            For an unknown variable (with a "did you mean"), one that takes no start value,
            a random factor on a non-Real, a relative factor around a zero start value, or a
            group_by that is not a grid factor; every grid value is also checked by type.
        """
        import dataclasses

        resolved = []
        for factor in self.grid:
            key = f"grid.{factor.name}"
            _factor_variable(system, factor.name, source=self.source, key=key)
            for i, value in enumerate(factor.values):
                try:  # the type check of --set and the system description
                    system.with_parameters({factor.name: value}, key=key)
                except ConfigError as exc:
                    raise ConfigError(f"value [{i}] = {value!r}: {exc.rule}", source=self.source,
                                      key=key) from None
        for factor in self.random:
            key = f"random.{factor.name}"
            var = _factor_variable(system, factor.name, source=self.source, key=key)
            if var.type != "Real":
                raise ConfigError(f"a random factor must be a Real variable; '{factor.name}' is "
                                  f"{var.type}", source=self.source, key=key)
            if factor.distribution == "relative":
                start = _start_value(system, factor.name)
                if not (isinstance(start, float) and math.isfinite(start) and start != 0.0):
                    raise ConfigError(f"'relative' needs a finite, nonzero start value; the start "
                                      f"value of '{factor.name}' is {start!r} (use 'uniform')",
                                      source=self.source, key=key)
                bounds = sorted((start * (1 - factor.fraction), start * (1 + factor.fraction)))
                factor = dataclasses.replace(factor, low=bounds[0], high=bounds[1])
            resolved.append(factor)
        return dataclasses.replace(self, random=tuple(resolved))

    def points(self) -> list[RunPoint]:
        """Every run, in run order (requires :meth:`resolved` bounds for relative factors)."""
        if any(f.distribution == "relative" and math.isnan(f.low) for f in self.random):
            raise ValueError("relative factors are unresolved: call resolved(system) first")
        grid = list(itertools.product(*(f.values for f in self.grid))) if self.grid else [()]
        draws = [draw_random_values(self.random, seed=self.seed, sample=s) for s in range(self.samples)]
        names = [f.name for f in self.grid]
        points = []
        for g, grid_values in enumerate(grid):
            for s, drawn in enumerate(draws):
                points.append(RunPoint(run=g * self.samples + s,
                                       values=tuple(zip(names, grid_values)) + tuple(drawn.items())))
        return points

    def plan_key(self, system: SystemDescription, fmu_hashes: Mapping[str, str]) -> str:
        """sha256 of what decides the runs' results: factors, seed, samples, metrics, system, FMUs.

        ``--resume`` continues a sweep only under the same key.
        """
        config = system.to_dict()
        for entry in config["instances"].values():
            entry.pop("fmu", None)  # the place of the FMU does not matter, its content does
        content = {"samples": self.samples, "seed": self.seed, "settle_time": self.settle_time,
                   "metrics": list(self.metrics),
                   "grid": [[f.name, list(f.values)] for f in self.grid],
                   "random": [[f.name, f.distribution, f.low, f.high, f.mean, f.std, f.fraction,
                               list(f.clip) if f.clip else None] for f in self.random],
                   "system": config, "fmus": dict(sorted(fmu_hashes.items()))}
        text = json.dumps(content, sort_keys=True, default=repr)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()


def draw_random_values(factors, *, seed: int, sample: int) -> dict[str, float]:
    """The random factors' values of draw `sample`, from ``SeedSequence(seed, spawn_key=(sample,))``.

    A draw depends only on the seed and its index, never on how many workers there are or
    in which order runs finish; each factor takes its own child stream (by its place in
    the spec), so adding a factor at the end leaves the earlier factors' values unchanged.
    """
    root = np.random.SeedSequence(entropy=seed, spawn_key=(sample,))
    streams = root.spawn(len(factors))
    values = {}
    for factor, stream in zip(factors, streams):
        rng = np.random.Generator(np.random.PCG64(stream))
        if factor.distribution == "normal":
            value = rng.normal(factor.mean, factor.std)
            if factor.clip is not None:
                value = min(max(value, factor.clip[0]), factor.clip[1])
        else:  # uniform and relative (bounds resolved)
            value = rng.uniform(factor.low, factor.high)
        values[factor.name] = float(value)
    return values


def _start_value(system: SystemDescription, name: str):
    configured = system.parameter_values()
    if name in configured:
        value = configured[name]
    else:
        var = system.variable(name)
        value = parse_value(var.start, var.type) if var.start is not None else None
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else value


def _factor_variable(system: SystemDescription, name: str, *, source, key):
    instance, dot, variable = name.partition(".")
    if not dot:
        raise ConfigError(f"a factor is named 'instance.variable', got '{name}'", source=source, key=key)
    if instance not in system.instance_names:
        raise ConfigError(f"unknown instance '{instance}'" + did_you_mean(instance, system.instance_names),
                          source=source, key=key)
    model = system.instance(instance).model
    var = model.variable(variable)
    if var is None:
        raise ConfigError(f"instance '{instance}' has no variable '{variable}'"
                          + did_you_mean(variable, model.names), source=source, key=key)
    if not var.settable:
        raise ConfigError(f"'{name}' has causality '{var.causality}' and variability '{var.variability}'; "
                          "only parameters and inputs take start values", source=source, key=key)
    return var


# ----------------------------------------------------------------------------- loading

def _number(value, *, source, key, what="must be a finite number") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{what}, got {value!r}", source=source, key=key)
    return float(value)


def _check_keys(table: Mapping, allowed, *, source, where: str) -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(f"unknown key '{key}'" + did_you_mean(key, allowed) + "; allowed: "
                              + ", ".join(allowed), source=source, key=f"{where}.{key}" if where else key)


def _pair(value, *, source, key, what) -> tuple[float, float]:
    if not (isinstance(value, list) and len(value) == 2):
        raise ConfigError(f"{what} must be [low, high], got {value!r}", source=source, key=key)
    low, high = (_number(v, source=source, key=key, what=f"{what} must hold two finite numbers")
                 for v in value)
    if not low < high:
        raise ConfigError(f"{what} needs low < high, got [{low!r}, {high!r}]", source=source, key=key)
    return low, high


def _random_factor(name: str, entry, *, source) -> RandomFactor:
    key = f"random.{name}"
    if not isinstance(entry, dict):
        raise ConfigError("a random factor is an inline table, e.g. { uniform = [0.0, 2.0] }, "
                          "{ relative = 0.3 } or { normal = [mean, std], clip = [low, high] }; "
                          f"got {entry!r}", source=source, key=key)
    _check_keys(entry, _RANDOM_KEYS, source=source, where=key)
    given = [d for d in _DISTRIBUTIONS if d in entry]
    if len(given) != 1:
        raise ConfigError("give exactly one of " + ", ".join(_DISTRIBUTIONS)
                          + (f"; got {', '.join(given)}" if given else ""), source=source, key=key)
    kind = given[0]
    if "clip" in entry and kind != "normal":
        raise ConfigError("'clip' applies to a normal draw only", source=source, key=f"{key}.clip")
    here = f"{key}.{kind}"
    if kind == "uniform":
        low, high = _pair(entry[kind], source=source, key=here, what="uniform")
        return RandomFactor(name=name, distribution=kind, low=low, high=high)
    if kind == "relative":
        fraction = _number(entry[kind], source=source, key=here,
                           what="relative is a fraction in (0, 1], e.g. 0.3 for +-30 %")
        if not 0 < fraction <= 1:
            raise ConfigError(f"relative is a fraction in (0, 1], e.g. 0.3 for +-30 %; got {fraction!r}",
                              source=source, key=here)
        return RandomFactor(name=name, distribution=kind, fraction=fraction)
    value = entry[kind]
    if not (isinstance(value, list) and len(value) == 2):
        raise ConfigError(f"normal must be [mean, std], got {value!r}", source=source, key=here)
    mean, std = (_number(v, source=source, key=here, what="normal must hold two finite numbers") for v in value)
    if std <= 0:
        raise ConfigError(f"the standard deviation must be > 0, got {std!r}", source=source, key=here)
    clip = _pair(entry["clip"], source=source, key=f"{key}.clip", what="clip") if "clip" in entry else None
    return RandomFactor(name=name, distribution=kind, mean=mean, std=std, clip=clip)


def sweep_spec_from_dict(data: Mapping[str, Any], *, base_dir: Path | str = ".",
                         source: str | None = None) -> SweepSpec:
    """Check parsed TOML data and build a :class:`SweepSpec` (the format is in the module docstring).

    Parameters
    ----------
    data : mapping
        Tables ``sweep``, ``experiment``, ``grid``, ``random``.
    base_dir : path
        ``sweep.system`` is relative to this directory (the spec file's).
    source : str, optional
        The file name, for messages.

    Raises
    ------
    ConfigError
        Naming the file, the key and the rule.
    """
    _check_keys(data, _TOP_KEYS, source=source, where="")
    for table in _TOP_KEYS:
        if table in data and not isinstance(data[table], dict):
            raise ConfigError(f"[{table}] must be a table", source=source, key=table)
    sweep = data.get("sweep", {})
    _check_keys(sweep, _SWEEP_KEYS, source=source, where="sweep")

    system_path = None
    if "system" in sweep:
        if not isinstance(sweep["system"], str) or not sweep["system"]:
            raise ConfigError(f"must be the path of a system description, got {sweep['system']!r}",
                              source=source, key="sweep.system")
        system_path = (Path(base_dir) / sweep["system"]).resolve()
        if not system_path.is_file():
            raise ConfigError(f"the system description {sweep['system']!r} does not exist (paths are "
                              "relative to the spec file)", source=source, key="sweep.system")

    def integer(name, default, minimum):
        value = sweep.get(name, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ConfigError(f"must be an integer >= {minimum}, got {value!r}", source=source,
                              key=f"sweep.{name}")
        return value

    samples = integer("samples", 1, 1)
    seed = integer("seed", 0, 0)
    settle_time = _number(sweep.get("settle_time", 5.0), source=source, key="sweep.settle_time",
                          what="must be a finite number of seconds >= 0")
    if settle_time < 0:
        raise ConfigError(f"must be >= 0 s, got {settle_time!r}", source=source, key="sweep.settle_time")
    metrics = sweep.get("metrics", list(METRICS))
    if not (isinstance(metrics, list) and metrics and all(isinstance(m, str) for m in metrics)):
        raise ConfigError(f"must be a non-empty array of metric names ({', '.join(METRICS)}), got "
                          f"{metrics!r}", source=source, key="sweep.metrics")
    for i, name in enumerate(metrics):
        if name not in METRICS:
            raise ConfigError(f"unknown metric '{name}'" + did_you_mean(name, METRICS) + "; known: "
                              + ", ".join(METRICS), source=source, key=f"sweep.metrics[{i}]")
    if len(set(metrics)) != len(metrics):
        raise ConfigError("each metric may appear once", source=source, key="sweep.metrics")
    keep_traces = sweep.get("keep_traces", False)
    if not isinstance(keep_traces, bool):
        raise ConfigError(f"must be true or false, got {keep_traces!r}", source=source, key="sweep.keep_traces")

    experiment = data.get("experiment", {})
    _check_keys(experiment, _EXPERIMENT_KEYS, source=source, where="experiment")
    overrides = []
    for name, value in experiment.items():
        number = _number(value, source=source, key=f"experiment.{name}", what="must be a finite number of seconds")
        if number <= 0:
            raise ConfigError(f"must be > 0 s, got {value!r}", source=source, key=f"experiment.{name}")
        overrides.append((name, number))

    grid = []
    for name, values in data.get("grid", {}).items():
        if not (isinstance(values, list) and values):
            raise ConfigError(f"a grid factor is a non-empty array of values, got {values!r}",
                              source=source, key=f"grid.{name}")
        if len(set(map(repr, values))) != len(values):
            raise ConfigError("each value may appear once", source=source, key=f"grid.{name}")
        grid.append(GridFactor(name=name, values=tuple(values)))
    random = [_random_factor(name, entry, source=source) for name, entry in data.get("random", {}).items()]
    names = [f.name for f in grid] + [f.name for f in random]
    for name in names:
        if names.count(name) > 1:
            raise ConfigError(f"'{name}' is both a grid and a random factor", source=source, key=f"random.{name}")
    if not names:
        raise ConfigError("give at least one factor in [grid] or [random]", source=source, key="grid")
    if not random and samples > 1:
        raise ConfigError(f"samples = {samples} without [random] factors would repeat identical runs",
                          source=source, key="sweep.samples")

    group_by = sweep.get("group_by")
    if group_by is not None:
        grid_names = [f.name for f in grid]
        if group_by not in grid_names:
            raise ConfigError(f"must name a grid factor, got {group_by!r}"
                              + did_you_mean(str(group_by), grid_names)
                              + ("; grid factors: " + ", ".join(grid_names) if grid_names else "; there is no [grid]"),
                              source=source, key="sweep.group_by")
    elif grid:
        group_by = grid[0].name

    return SweepSpec(system_path=system_path, samples=samples, seed=seed, settle_time=settle_time,
                     metrics=tuple(metrics), keep_traces=keep_traces, group_by=group_by,
                     experiment=tuple(overrides), grid=tuple(grid), random=tuple(random), source=source,
                     raw=json.loads(json.dumps(dict(data))))


def find_sweep_spec(spec: str | Path) -> Path:
    """The spec file: `spec` if it exists, else a file of that name beside the paper's system.

    ``robustness.toml`` (or ``robustness``) therefore finds the shipped study beside the
    ``paper.toml`` that :func:`cosim.experiments.runner.find_paper_config` finds (in the
    package, ``cosim/experiments/configs/``; in a checkout, ``experiments/``).

    Raises
    ------
    ConfigError
        If neither exists.
    """
    from ..experiments.runner import find_paper_config

    path = Path(spec)
    if path.is_file():
        return path
    if path.parent == Path("."):
        name = path.name if path.suffix == ".toml" else f"{path.name}.toml"
        try:
            shipped = find_paper_config().with_name(name)
        except ConfigError:
            shipped = None
        if shipped is not None and shipped.is_file():
            return shipped
    raise ConfigError("sweep spec does not exist (nor does a shipped study of that name)", source=str(path))


def load_sweep_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep spec (relative paths inside are relative to the file).

    Raises
    ------
    ConfigError
        For a missing file, invalid TOML or a broken rule; the message names the file,
        the key and the rule.
    """
    path = find_sweep_spec(path)
    source = str(path)
    try:
        with open(path, "rb") as stream:
            data = tomllib.load(stream)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", source=source) from None
    return sweep_spec_from_dict(data, base_dir=path.parent, source=source)
