"""Experiment grids: benchmarks × seeds × methods (× overrides), read from YAML and validated."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from velm.errors import ConfigError, VelmError
from velm.train.methods import names as method_names
from velm.train.config import PRESETS, apply_overrides, preset, resolve_run_card

__all__ = ["Grid", "Cell", "load_grid", "grid_from_dict"]

_FIELDS = {"name", "benchmarks", "seeds", "methods", "preset", "overrides", "per_benchmark", "per_method",
           "backend", "workers", "ray_address", "retries"}
METHODS = method_names()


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


def _list(raw: Mapping, key: str, kind: type) -> tuple:
    v = raw.get(key)
    if isinstance(v, kind):
        v = [v]
    if not isinstance(v, list) or not v or not all(isinstance(x, kind) and not isinstance(x, bool) for x in v):
        raise ConfigError(f"grid field '{key}': expected a non-empty list of {kind.__name__}, got {v!r}")
    return tuple(v)


def grid_from_dict(raw: Mapping[str, Any]) -> Grid:
    """Validate a grid; every cell's configuration is built once here so that a typo fails before any run."""
    if not isinstance(raw, Mapping):
        raise ConfigError("a grid must be a mapping of fields")
    unknown = set(raw) - _FIELDS
    if unknown:
        raise ConfigError(f"unknown grid field(s) {sorted(unknown)}; known: {sorted(_FIELDS)}")
    name = raw.get("name", "experiment")
    if not isinstance(name, str) or not name or "/" in name:
        raise ConfigError(f"grid field 'name': expected a simple name, got {name!r}")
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
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"grid field 'workers': expected a positive integer, got {workers!r}")
    retries = raw.get("retries", 1)
    if not isinstance(retries, int) or retries < 0:
        raise ConfigError(f"grid field 'retries': expected a non-negative integer, got {retries!r}")
    for key in ("overrides", "per_benchmark", "per_method"):
        if raw.get(key) is not None and not isinstance(raw[key], Mapping):
            raise ConfigError(f"grid field '{key}': expected a mapping")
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
    """Read a grid from YAML (or JSON)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"no such grid file: {p}")
    try:
        raw = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: cannot be read: {exc}") from exc
    return grid_from_dict(raw)
