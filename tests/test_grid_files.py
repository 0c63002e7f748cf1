"""Grid files: binary, garbled or mistyped files and fields are ConfigErrors naming the file and field."""

from __future__ import annotations

import pytest
import yaml

from velm.errors import ConfigError
from velm.experiments.grid import grid_from_dict, load_grid
from velm.experiments.runner import run

GOOD = {"name": "g", "benchmarks": ["pendulum"], "seeds": [0], "methods": ["velm"], "preset": "quick"}


def test_good_grid_loads(tmp_path):
    p = tmp_path / "g.yaml"
    p.write_text(yaml.safe_dump(GOOD))
    assert load_grid(p).cells()[0].id == "pendulum-velm-s0"


@pytest.mark.parametrize("field,value,fragment", [
    ("workers", 0, "'workers'"),
    ("workers", -3, "'workers'"),
    ("workers", True, "'workers'"),
    ("workers", "4", "'workers'"),
    ("workers", 10**9, "'workers'"),
    ("retries", -1, "'retries'"),
    ("retries", 2.5, "'retries'"),
    ("retries", False, "'retries'"),
    ("name", "../escaped", "'name'"),
    ("name", "a/b", "'name'"),
    ("name", ".hidden", "'name'"),
    ("name", ["g"], "'name'"),
    ("seeds", [True], "'seeds'"),
    ("seeds", "0", "'seeds'"),
    ("seeds", [], "'seeds'"),
    ("benchmarks", [1], "'benchmarks'"),
    ("benchmarks", ["no_such_benchmark"], "grid cell"),
    ("methods", ["ppo"], "'methods'"),
    ("preset", ["quick"], "'preset'"),
    ("preset", "nope", "'preset'"),
    ("backend", {"a": 1}, "'backend'"),
    ("backend", "slurm", "'backend'"),
    ("ray_address", 5, "'ray_address'"),
    ("overrides", [1, 2], "'overrides'"),
    ("per_benchmark", {"pendulum": [1]}, "'per_benchmark.pendulum'"),
    ("per_method", {"velm": "fast"}, "'per_method.velm'"),
    (3, "x", "unknown grid field"),
    ("overrides", {7: 6}, "'overrides': keys must be strings"),
    ("per_method", {"velm": {None: 1}}, "'per_method.velm': keys must be strings"),
])
def test_bad_fields_name_the_field(field, value, fragment):
    with pytest.raises(ConfigError) as exc:
        grid_from_dict({**GOOD, field: value})
    assert fragment in str(exc.value)


@pytest.mark.parametrize("content,fragment", [
    (b"\x89PNG\r\n\x1a\n\x00\x00", "not UTF-8 text"),
    (b"name: g\x00", "NUL"),
    (b"benchmarks: [pendulum\n", "cannot be read"),
    (b"seeds: [" * 100, "nested more than"),
    (b"- 1\n- 2\n", "mapping"),
    (b"", "mapping"),
    (b"seeds: [" + b"9" * 5000 + b"]", "cannot be read"),
    ("".join(" " * i + "k:\n" for i in range(1200)).encode(), ""),
])
def test_bad_files_name_the_file(tmp_path, content, fragment):
    p = tmp_path / "grid.yaml"
    p.write_bytes(content)
    with pytest.raises(ConfigError) as exc:
        load_grid(p)
    assert fragment in str(exc.value) and str(p) in str(exc.value)


def test_run_refuses_bad_workers_before_writing(tmp_path):
    for workers in (0, -1, True, "2"):
        with pytest.raises(ConfigError, match="workers"):
            run(GOOD, tmp_path, workers=workers)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("path", ["a\x00b.yaml", "x" * 5000 + ".yaml", 5, None])
def test_unusable_paths_are_config_errors(path):
    with pytest.raises(ConfigError):
        load_grid(path)
