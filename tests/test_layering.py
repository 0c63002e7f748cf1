"""The package layers: no module imports a higher package, and the low modules load nothing heavy.

Every ``import`` statement under src/velm counts, at module level or inside a function, ``TYPE_CHECKING`` or
not. The package of a module is its first name below ``velm`` (``velm.reach.engine`` -> ``reach``,
``velm.errors`` -> ``errors``). The root package ``velm`` is a lazy facade (``velm.make``, ``velm.train``): its
own imports are not checked here, but importing it by its bare name counts as importing its highest export.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

import velm

#: low -> high; packages on one level may import each other as long as the package graph has no cycle
LAYERS: list[tuple[str, ...]] = [
    ("errors",),
    ("rounding", "datafile", "configtree"),
    ("certificate",),  # the checker is independent of the verifier: it imports velm.errors only
    ("expr", "interval"),
    ("spec",),
    ("reach",),
    ("model",),
    ("benchmarks",),
    ("control", "mbppo"),
    ("shield", "spice"),
    ("train",),
    ("deploy",),
    ("experiments",),
    ("velm",),  # the bare root facade: `import velm; velm.make(...)` (velm.train is the highest it exposes)
    ("bench",),
    ("cli",),
]
LEVEL = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}

SRC = Path(velm.__file__).resolve().parent
HEAVY = ("torch", "gymnasium", "stable_baselines3")


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_of(dotted: str) -> str:
    """``velm.reach.engine`` -> ``reach``; the root ``velm`` -> ``velm``."""
    parts = dotted.split(".")
    return parts[1] if len(parts) > 1 else "velm"


def _is_velm_module(name: str) -> bool:
    return (SRC / f"{name}.py").exists() or (SRC / name / "__init__.py").exists()


def imported_modules(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, dotted velm module) for every import of velm code in ``source``, nested ones included."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "velm"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing module's package
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "velm":
                continue
            if target == "velm":  # `from velm import expr` is velm.expr; `from velm import make` is the facade
                out += [(node.lineno, f"velm.{a.name}" if _is_velm_module(a.name) else "velm") for a in node.names]
            else:
                out.append((node.lineno, target))
    return out


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """The imports of ``source`` (the code of ``module``) that go to a higher package, as readable lines."""
    src_pkg = package_of(module)
    bad = []
    for line, target in imported_modules(source, module, is_package):
        dst_pkg = package_of(target)
        if dst_pkg not in LEVEL:
            bad.append(f"{module}:{line} imports {target}: package {dst_pkg!r} is not in LAYERS")
        elif LEVEL[dst_pkg] > LEVEL[src_pkg]:
            bad.append(f"{module}:{line} imports {target} ({dst_pkg} is above {src_pkg})")
    return bad


def library_modules() -> list[tuple[Path, str]]:
    return [(p, module_name(p)) for p in sorted(SRC.rglob("*.py")) if module_name(p) != "velm"]


def test_every_package_has_a_layer():
    packages = {package_of(m) for _, m in library_modules()}
    assert packages - set(LEVEL) == set(), "add the new package to LAYERS in tests/test_layering.py"


def test_no_module_imports_a_higher_package():
    bad = []
    for path, module in library_modules():
        bad += upward_imports(path.read_text(), module, path.name == "__init__.py")
    assert bad == [], "\n".join(bad)


def test_the_package_graph_has_no_cycle():
    edges: dict[str, set[str]] = {}
    for path, module in library_modules():
        for _, target in imported_modules(path.read_text(), module, path.name == "__init__.py"):
            if package_of(target) != package_of(module):
                edges.setdefault(package_of(module), set()).add(package_of(target))
    done: set[str] = set()

    def visit(pkg: str, stack: tuple[str, ...]) -> None:
        assert pkg not in stack, f"import cycle between packages: {' -> '.join((*stack, pkg))}"
        if pkg in done:
            return
        for nxt in sorted(edges.get(pkg, ())):
            visit(nxt, (*stack, pkg))
        done.add(pkg)

    for pkg in sorted(edges):
        visit(pkg, ())


@pytest.mark.parametrize("source, module, expected", [
    ("from velm.train import train\n", "velm.reach.engine", 1),
    ("def f():\n    import velm.shield.shield\n", "velm.control.distill", 1),
    ("import velm\n", "velm.spec.parser", 1),
    ("from velm import make\n", "velm.model.env", 1),
    ("from velm import expr\n", "velm.spec.parser", 0),
    ("from ..errors import VelmError\nfrom ..train import loop\n", "velm.reach.engine", 1),
    ("from velm.reach import reach\nfrom velm.errors import VelmError\n", "velm.control.distill", 0),
    ("from velm.nowhere import x\n", "velm.cli", 1),
])
def test_the_checker_catches_upward_imports(source, module, expected):
    assert len(upward_imports(source, module)) == expected


def _run_fresh(code: str) -> str:
    """stdout of ``python -c code`` in a fresh interpreter that imports this checkout's velm."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC.parent), os.environ.get("PYTHONPATH", "")])}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stdout


def test_import_velm_interval_does_not_load_torch():
    assert _run_fresh("import velm.interval, sys; print('torch' in sys.modules)").strip() == "False"


@pytest.mark.parametrize("module", ["velm", "velm.errors", "velm.rounding", "velm.expr", "velm.interval",
                                    "velm.spec", "velm.reach", "velm.certificate"])
def test_low_modules_load_no_rl_stack(module):
    loaded = _run_fresh(f"import {module}, sys; print(' '.join(sorted(sys.modules)))").split()
    heavy = sorted({m.split(".")[0] for m in loaded if m.split(".")[0] in HEAVY})
    assert heavy == [], f"import {module} loads {heavy}"
    velm_modules = [m for m in loaded if m.startswith("velm.")]
    if module == "velm":  # the facade loads nothing until an attribute is used
        assert velm_modules == []
    else:
        above = sorted({package_of(m) for m in velm_modules if LEVEL[package_of(m)] > LEVEL[package_of(module)]})
        assert above == [], f"import {module} loads higher packages {above}"


def test_the_facade_loads_on_use_and_gymnasium_ids_stay_registered():
    code = (
        "import velm, sys\n"
        "env = velm.make('pendulum', horizon=5)\n"
        "import gymnasium\n"
        "print(env.unwrapped.card.horizon, gymnasium.make('velm/CartPole-v0').unwrapped.card.name,\n"
        "      callable(velm.train), velm.train.TrainConfig.__name__, velm.reach.reach.__name__)\n"
    )
    assert _run_fresh(code).split() == ["5", "cartpole", "True", "TrainConfig", "reach"]
    assert _run_fresh("import gymnasium, velm\nprint(gymnasium.make('velm/Pendulum-v0').unwrapped.card.name)"
                      ).strip() == "pendulum"  # Gymnasium loaded first: import velm registers the ids
    assert _run_fresh("import gymnasium\nprint(gymnasium.make('velm.benchmarks:velm/LALO-v0').unwrapped.card.name)"
                      ).strip() == "lalo"
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        velm.nothing  # noqa: B018
