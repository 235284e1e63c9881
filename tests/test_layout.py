"""The shape of the package: the library never imports the command line, the commands import
one another without a circle, and the wheel installs rfjax alone, commands included.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "rfjax"
COMMAND_LAYER = ("rfjax.cli", "rfjax.__main__", "rfjax.experiments")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_command_layer(name: str) -> bool:
    return any(name == layer or name.startswith(layer + ".") for layer in COMMAND_LAYER)


def _imports(path: Path) -> set[str]:
    """Every module that ``path`` imports, at the top or inside a function, relative ones resolved."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)  # `from . import paper_figures`
    return found


LIBRARY = sorted(p for p in PACKAGE.rglob("*.py") if not _is_command_layer(_module_name(p)))
COMMANDS = sorted((PACKAGE / "experiments").glob("*.py"))


def test_a_fresh_interpreter_importing_the_library_loads_no_command_line():
    """``import rfjax.sweep`` (and every other library module) leaves rfjax.cli and rfjax.experiments unloaded."""
    library = [_module_name(p) for p in LIBRARY if p.name != "__init__.py"]
    code = "import importlib, sys\nfor m in sys.argv[1:]: importlib.import_module(m)\nprint(*sorted(sys.modules))"
    for modules in (["rfjax.sweep"], library):
        loaded = subprocess.run([sys.executable, "-c", code, *modules], capture_output=True, text=True, check=True)
        names = loaded.stdout.split()
        assert set(modules) <= set(names)
        assert [n for n in names if _is_command_layer(n) or n.split(".")[0] == "experiments"] == []


MODEL_SIDE = ("rfjax.rollout", "rfjax.oracle", "rfjax.rotorcraft", "rfjax.formation", "rfjax.flight", "rfjax.lqr",
              "rfjax.tracking", "rfjax.output_regulation")  # fmt: skip


# What learns from data: it imports the data contract and one another only.
MODEL_FREE = ("rfjax.learner", "rfjax.blocks", "rfjax.regulator", "rfjax.certificate")


@pytest.mark.parametrize("module", MODEL_FREE)
def test_the_learner_sees_only_data(module):
    """The learner's import closure, in a fresh interpreter: the data contract, never the simulator or the model.

    The package's ``__init__`` (which re-exports everything) is bypassed by a bare package
    module, so only what the module itself pulls in gets loaded.
    """
    code = (
        "import sys, types\n"
        f"package = types.ModuleType('rfjax'); package.__path__ = [{str(PACKAGE)!r}]; sys.modules['rfjax'] = package\n"
        f"import {module}\n"
        "print(*sorted(m for m in sys.modules if m.startswith('rfjax')))"
    )
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert module in loaded and "rfjax.data" in loaded
    assert [m for m in loaded if m in MODEL_SIDE] == []
    path = PACKAGE / (module.split(".")[1] + ".py")
    assert not [m for m in _imports(path) if m.startswith(MODEL_SIDE)]
    # ... and the simulator imports the same contract, not the learner.
    assert "rfjax.data" in _imports(PACKAGE / "rollout.py")
    assert not [m for m in _imports(PACKAGE / "rollout.py") if m.startswith("rfjax.learner")]


def test_no_library_module_names_the_command_line():
    """Not even in a function-level import: the library does not know it has a command line."""
    for path in LIBRARY:
        assert not [m for m in _imports(path) if _is_command_layer(m)], path


def test_the_commands_import_one_another_without_a_circle():
    graph = {_module_name(p): {m for m in _imports(p) if m.startswith("rfjax.experiments.")} for p in COMMANDS}
    graph = {name: targets & set(graph) - {name} for name, targets in graph.items()}
    done, path = set(), []

    def visit(name):
        assert name not in path, f"import circle: {' -> '.join(path[path.index(name) :] + [name])}"
        if name in done:
            return
        path.append(name)
        for target in sorted(graph[name]):
            visit(target)
        path.pop()
        done.add(name)

    for name in sorted(graph):
        visit(name)
    assert graph["rfjax.experiments.paper_formation"] >= {"rfjax.experiments.paper_scenario"}


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The wheel, built from this tree and installed into a fresh virtual environment (its
    dependencies taken from this one's site-packages); returns the wheel and the environment."""
    tmp = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q", "-w", str(tmp)], check=True)
    (wheel,) = tmp.glob("rfjax-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--no-deps", "-q", str(wheel)]
    subprocess.run(pip, check=True)
    site = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    # jax, numpy and the rest from this environment, behind the wheel's rfjax; its .pth files
    # (this tree's editable install) are not read from there.
    Path(site, "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return wheel, venv


def test_the_wheel_holds_rfjax_alone_with_its_commands(installed):
    wheel, _ = installed
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"rfjax", wheel.name.split("-py3")[0] + ".dist-info"}
    commands = {"paper_formation", "paper_scenario", "paper_figures", "gamma_study", "worst_case"}
    assert {f"rfjax/experiments/{c}.py" for c in commands} <= set(names)


def test_the_installed_commands_run_outside_the_repository(installed, tmp_path):
    _, venv = installed
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def rfjax(*args):
        return subprocess.run([str(venv / "bin" / "rfjax"), *args], capture_output=True, text=True, cwd=tmp_path, env=env)

    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import rfjax.experiments.paper_formation as m; print(m.__file__)"],
        capture_output=True, text=True, cwd=tmp_path, env=env, check=True,
    ).stdout  # fmt: skip
    assert where.startswith(str(venv)), where
    for command in ("paper", "sweep", "worst-case"):
        shown = rfjax(command, "--help")
        assert shown.returncode == 0 and "--config FILE.toml" in shown.stdout, shown.stderr
    refused = rfjax("worst-case", "--out", str(tmp_path / "out"), "--starts", "0")
    assert refused.returncode == 2 and "--starts: must be an integer >= 1" in refused.stderr
