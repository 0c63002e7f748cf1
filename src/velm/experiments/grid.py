"""Experiment grids: benchmarks × seeds × methods (× overrides), read from YAML and validated."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping


from velm.datafile import existing_file, parse_data, read_text_file
from velm.errors import ConfigError, VelmError
from velm.train.methods import names as method_names
from velm.train.config import PRESETS, apply_overrides, preset, resolve_run_card

__all__ = ["Grid", "Cell", "load_grid", "grid_from_dict", "check_workers"]

_FIELDS = {"name", "benchmarks", "seeds", "methods", "preset", "overrides", "per_benchmark", "per_method",
           "backend", "workers", "ray_address", "retries"}
METHODS = method_names()
#: grid names become directory names: letters, digits, '_', '-' and '.' (not first), at most 64 characters
_GRID_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}\Z")
#: the most workers, retries, seeds and benchmarks a grid may ask for
MAX_WORKERS = 1024
MAX_RETRIES = 100
MAX_LIST = 10_000


@dataclass(frozen=True)
class Cell:
    """One run of the grid; its run directory is ``<experiment>/cells/<id>``."""

    benchmark: str
    method: str
    seed: int
    preset: str
    overrides: Mapping[str, Any]

    @property
    def id(self) -> str:
        name = Path(self.benchmark).stem if self.benchmark.endswith((".yaml", ".yml", ".toml", ".json")) else self.benchmark
        return f"{name}-{self.method}-s{self.seed}"


@dataclass(frozen=True)
class Grid:
    """The cells of an experiment and how to run them."""

    name: str
    benchmarks: tuple[str, ...]
    seeds: tuple[int, ...]
    methods: tuple[str, ...] = ("velm", "sac")
    preset: str = "quick"
    overrides: Mapping[str, Any] = field(default_factory=dict)
    per_benchmark: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    per_method: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    backend: str = "local"
    workers: int | None = None
    ray_address: str | None = None
    retries: int = 1

    def cells(self) -> list[Cell]:
        out = []
        for b in self.benchmarks:
            for m in self.methods:
                for s in self.seeds:
                    ov = {**self.overrides, **self.per_benchmark.get(b, {}), **self.per_method.get(m, {})}
                    out.append(Cell(b, m, s, self.preset, ov))
        return out

    def to_dict(self) -> dict:
        return {"name": self.name, "benchmarks": list(self.benchmarks), "seeds": list(self.seeds),
                "methods": list(self.methods), "preset": self.preset, "overrides": dict(self.overrides),
                "per_benchmark": {k: dict(v) for k, v in self.per_benchmark.items()},
                "per_method": {k: dict(v) for k, v in self.per_method.items()},
                "backend": self.backend, "workers": self.workers, "ray_address": self.ray_address,
                "retries": self.retries}


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def _list(raw: Mapping, key: str, kind: type) -> tuple:
    v = raw.get(key)
    if isinstance(v, kind) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, list) or not v or not all(isinstance(x, kind) and not isinstance(x, bool) for x in v):
        raise ConfigError(f"grid field '{key}': expected a non-empty list of {kind.__name__}, got {_short(v)}")
    if len(v) > MAX_LIST:
        raise ConfigError(f"grid field '{key}': at most {MAX_LIST} entries, got {len(v)}")
    return tuple(v)


def check_workers(workers: Any, what: str = "workers") -> int | None:
    """``workers`` if it is None or an integer from 1 to MAX_WORKERS, else a ConfigError naming ``what``."""
    if workers is None:
        return None
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= MAX_WORKERS:
        raise ConfigError(f"{what}: expected a positive integer of at most {MAX_WORKERS}, got {_short(workers)}")
    return workers


def _check_fields(raw: Any) -> None:
    """The grid's own fields: the mapping, its keys and every scalar field's type and range."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"a grid must be a mapping of fields, got {type(raw).__name__}")
    unknown = set(raw) - _FIELDS
    if unknown:
        raise ConfigError(f"unknown grid field(s) {sorted(map(str, unknown))}; known: {sorted(_FIELDS)}")
    name = raw.get("name", "experiment")
    if not isinstance(name, str) or not _GRID_NAME.match(name):
        raise ConfigError(f"grid field 'name': expected a simple name (letters, digits, '_', '-', '.'; it names "
                          f"the output directory), got {_short(name)}")
    for key in ("preset", "backend", "ray_address"):
        if raw.get(key) is not None and not isinstance(raw[key], str):
            raise ConfigError(f"grid field '{key}': expected a string, got {_short(raw[key])}")
    check_workers(raw.get("workers"), "grid field 'workers'")
    retries = raw.get("retries", 1)
    if isinstance(retries, bool) or not isinstance(retries, int) or not 0 <= retries <= MAX_RETRIES:
        raise ConfigError(f"grid field 'retries': expected an integer from 0 to {MAX_RETRIES}, got {_short(retries)}")
    for key in ("overrides", "per_benchmark", "per_method"):
        if raw.get(key) is not None and not isinstance(raw[key], Mapping):
            raise ConfigError(f"grid field '{key}': expected a mapping, got {type(raw[key]).__name__}")
    for key in ("per_benchmark", "per_method"):
        for sub, v in (raw.get(key) or {}).items():
            if not isinstance(v, Mapping):
                raise ConfigError(f"grid field '{key}.{sub}': expected a mapping of overrides, got {_short(v)}")
            _check_keys(v, f"{key}.{sub}")
        _check_keys(raw.get(key) or {}, key)
    _check_keys(raw.get("overrides") or {}, "overrides")


def _check_keys(mapping: Mapping, where: str) -> None:
    bad = [k for k in mapping if not isinstance(k, str)]
    if bad:
        raise ConfigError(f"grid field '{where}': keys must be strings, got {_short(bad[0])}")


def grid_from_dict(raw: Mapping[str, Any]) -> Grid:
    """Validate a grid; every cell's configuration is built once here so that a typo fails before any run."""
    _check_fields(raw)
    name = raw.get("name", "experiment")
    benchmarks = _list(raw, "benchmarks", str)
    seeds = _list(raw, "seeds", int)
    methods = _list(raw, "methods", str) if "methods" in raw else ("velm", "sac")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ConfigError(f"grid field 'methods': unknown method(s) {bad}; known: {list(METHODS)}")
    pre = raw.get("preset", "quick")
    if pre not in PRESETS:
        raise ConfigError(f"grid field 'preset': unknown preset {pre!r}; presets: {list(PRESETS)}")
    backend = raw.get("backend", "local")
    if backend not in ("local", "ray"):
        raise ConfigError(f"grid field 'backend': expected 'local' or 'ray', got {backend!r}")
    workers = raw.get("workers")
    retries = raw.get("retries", 1)
    grid = Grid(name=name, benchmarks=benchmarks, seeds=seeds, methods=methods, preset=pre,
                overrides=dict(raw.get("overrides") or {}), per_benchmark=dict(raw.get("per_benchmark") or {}),
                per_method=dict(raw.get("per_method") or {}), backend=backend, workers=workers,
                ray_address=raw.get("ray_address"), retries=retries)
    ids = set()
    for cell in grid.cells():
        try:
            cfg = apply_overrides(preset(cell.benchmark, cell.preset, method=cell.method, seed=cell.seed),
                                  cell.overrides)
            resolve_run_card(cfg)   # the card overrides are checked against the card itself
        except VelmError as exc:
            raise ConfigError(f"grid cell {cell.id}: {exc}") from exc
        if cell.id in ids:
            raise ConfigError(f"two cells share the id {cell.id}: benchmark names must differ")
        ids.add(cell.id)
    return grid


def load_grid(path: str | Path) -> Grid:
    """Read a grid from YAML (or JSON); an unreadable, binary or garbled file is a ConfigError naming it."""
    p = existing_file(path, ConfigError, "grid file")
    suffix = ".json" if p.suffix == ".json" else ".yaml"  # JSON is YAML too, but its own parser is stricter
    raw = parse_data(read_text_file(p, ConfigError, "grid file"), suffix, ConfigError, str(p))
    try:
        return grid_from_dict(raw)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None
