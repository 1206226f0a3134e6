"""The arrows of docs/architecture.md, read from the source: every import statement of every
production module (those inside functions too) against the packages its layer may use, no
private name imported from another module, and the client importable without the server's
stack."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# Which of harvest's packages each package may import (its own always). The wire models and the
# store are leaves; the server side (core, workers, service) never imports the client or the CLI.
MAY_IMPORT: dict[str, frozenset[str]] = {
    "harvest_wire": frozenset(),
    "harvest_store": frozenset(),
    "harvest_core": frozenset({"harvest_wire"}),
    "workers": frozenset({"harvest_core", "harvest_wire", "harvest_store"}),
    "service": frozenset({"workers", "harvest_core", "harvest_wire", "harvest_store"}),
    "harvest_client": frozenset({"harvest_wire"}),
    "harvest_cli": frozenset({"harvest_client", "service", "workers", "harvest_core", "harvest_wire", "harvest_store"}),
}
# Third-party stacks a package must not import: the wire is pydantic only, the store is SQL
# without the web, the core is a library without HTTP, SQL or queues.
WEB = frozenset({"fastapi", "starlette", "uvicorn", "jinja2", "multipart", "prometheus_client"})
SQL = frozenset({"sqlalchemy", "alembic", "psycopg"})
NUMERIC = frozenset({"torch", "numpy", "numba", "scipy", "safetensors", "matplotlib"})
MAY_NOT_USE: dict[str, frozenset[str]] = {
    "harvest_wire": WEB | SQL | NUMERIC | {"httpx", "pydantic_settings"},
    "harvest_store": WEB | NUMERIC | {"httpx"},
    "harvest_core": WEB | SQL | {"httpx"},
    "harvest_client": WEB | SQL | NUMERIC,
}


def _modules() -> list[tuple[str, Path]]:
    found = []
    for package in MAY_IMPORT:
        for path in sorted((REPO_ROOT / package).rglob("*.py")):
            if "migrations" in path.parts:
                continue  # Alembic's scripts, run by Alembic
            module = ".".join(path.relative_to(REPO_ROOT).with_suffix("").parts).removesuffix(".__init__")
            found.append((module, path))
    return found


def _imports(module: str, path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, imported module, names taken from it) for every import in the file."""
    package_parts = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name, []) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package_parts[: len(package_parts) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            found.append((node.lineno, target, [alias.name for alias in node.names]))
    return found


def _wrong_arrows(module: str, path: Path) -> list[str]:
    package = module.split(".")[0]
    allowed = MAY_IMPORT[package] | {package}
    forbidden = MAY_NOT_USE.get(package, frozenset())
    return [
        f"{path.name}:{line} imports {target}"
        for line, target, _names in _imports(module, path)
        if (target.split(".")[0] in MAY_IMPORT and target.split(".")[0] not in allowed)
        or target.split(".")[0] in forbidden
    ]


def _private_imports(module: str, path: Path) -> list[str]:
    return [
        f"{path.name}:{line} takes {name} from {target}"
        for line, target, names in _imports(module, path)
        if target.split(".")[0] in MAY_IMPORT and target != module
        for name in names
        if name.startswith("_") and not name.startswith("__")
    ]


MODULES = _modules()


def test_the_packages_are_found():
    assert {m.split(".")[0] for m, _ in MODULES} == set(MAY_IMPORT)


@pytest.mark.parametrize(("module", "path"), MODULES, ids=[m for m, _ in MODULES])
def test_every_arrow_points_the_right_way(module: str, path: Path):
    wrong = _wrong_arrows(module, path)
    package = module.split(".")[0]
    assert not wrong, f"{package} may import {sorted(MAY_IMPORT[package])} of harvest:\n" + "\n".join(wrong)


@pytest.mark.parametrize(("module", "path"), MODULES, ids=[m for m, _ in MODULES])
def test_no_private_name_is_imported_from_another_module(module: str, path: Path):
    private = _private_imports(module, path)
    assert not private, "a name used across modules is public:\n" + "\n".join(private)


def test_the_checks_catch_a_wrong_arrow_and_a_private_import(tmp_path: Path):
    """The scan itself, on planted files: the core importing the service (inside a function),
    the wire importing torch, the client importing the core, a private name across modules."""
    planted = tmp_path / "planted.py"
    planted.write_text("def f():\n    from service.routes.policies import _accept\n")
    assert _wrong_arrows("harvest_core.planted", planted) == ["planted.py:2 imports service.routes.policies"]
    assert _private_imports("harvest_core.planted", planted) == [
        "planted.py:2 takes _accept from service.routes.policies"
    ]
    planted.write_text("import torch\nfrom harvest_core.sim import scenario\n")
    assert _wrong_arrows("harvest_wire.planted", planted) == [
        "planted.py:1 imports torch",
        "planted.py:2 imports harvest_core.sim",
    ]
    assert _wrong_arrows("harvest_client.planted", planted) == [
        "planted.py:1 imports torch",
        "planted.py:2 imports harvest_core.sim",
    ]
    assert _wrong_arrows("harvest_cli.planted", planted) == []
    planted.write_text("from . import _helper\n")
    assert _private_imports("service.routes.planted", planted) == ["planted.py:1 takes _helper from service.routes"]


def test_the_client_imports_without_the_server_or_the_numeric_stack():
    """Nor httpx, which the client imports when one is made (half of the package's import time)."""
    code = (
        "import sys, harvest_client\n"
        "heavy = {'fastapi', 'starlette', 'sqlalchemy', 'torch', 'numba', 'numpy', 'service', 'workers', "
        "'harvest_core', 'harvest_store', 'harvest_cli', 'httpx'}\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in heavy)))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert done.returncode == 0, done.stderr[-500:]
    assert done.stdout.strip() == "", f"import harvest_client loaded: {done.stdout.strip()}"
