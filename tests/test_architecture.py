"""The layers hold (docs/architecture.md): the import contracts in pyproject.toml pass, a
contract with its exception removed (or a deliberately wrong one) fails, no first-party import
hides inside a function, no private name crosses modules, no module name means two things."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import tomllib
from collections import Counter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("groundstation", "firmware_sim", "quadcommon")

PENDING_FUNCTION_IMPORTS: set[tuple[str, str]] = set()
PENDING_PRIVATE_IMPORTS: set[tuple[str, str]] = set()
LINT_IMPORTS = shutil.which("lint-imports", path=str(Path(sys.executable).parent))


def _sources():
    for pkg in PACKAGES:
        yield from sorted((ROOT / pkg).rglob("*.py"))


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _first_party(name: str | None) -> bool:
    return bool(name) and name.split(".")[0] in PACKAGES


def _lint_imports(config: Path) -> subprocess.CompletedProcess:
    assert LINT_IMPORTS, "lint-imports (package import-linter) is not installed"
    return subprocess.run(
        [LINT_IMPORTS, "--config", str(config), "--no-cache"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _write_contracts(tmp_path: Path, contracts: list[dict]) -> Path:
    """A config file with pyproject's top-level settings and ``contracts``."""
    settings = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    lines = ["[tool.importlinter]"]
    lines += [f"{k} = {_toml(v)}" for k, v in settings.items() if k != "contracts"]
    for c in contracts:
        lines.append("\n[[tool.importlinter.contracts]]")
        lines += [f"{k} = {_toml(v)}" for k, v in c.items()]
    path = tmp_path / "contracts.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _contracts() -> list[dict]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]


@pytest.mark.slow
def test_the_import_contracts_hold():
    result = _lint_imports(ROOT / "pyproject.toml")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


@pytest.mark.slow
def test_a_contract_without_its_exceptions_or_turned_upside_down_fails(tmp_path):
    """Each contract's ``ignored_imports`` is needed (without it the contract breaks), and
    the layers contract really checks direction: reversed, it breaks."""
    contracts = _contracts()
    bad = []
    for c in contracts:
        if c.get("ignored_imports"):
            bad.append({k: v for k, v in c.items() if k != "ignored_imports"})
    layers = next(c for c in contracts if c["type"] == "layers")
    bad.append({**layers, "id": "upside-down", "layers": layers["layers"][::-1]})
    for contract in bad:
        result = _lint_imports(_write_contracts(tmp_path, [contract]))
        assert result.returncode != 0, f"{contract['id']} still holds:\n{result.stdout}"
        assert "BROKEN" in result.stdout


def _function_level_imports(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            for sub in ast.walk(node):
                if isinstance(sub, ast.ImportFrom) and (sub.level or _first_party(sub.module)):
                    yield sub.lineno, sub.module
                elif isinstance(sub, ast.Import):
                    for alias in sub.names:
                        if _first_party(alias.name):
                            yield sub.lineno, alias.name


def test_no_first_party_import_inside_a_function():
    """An import inside a function hides a cycle from the contracts and from the reader."""
    found = {
        (str(path.relative_to(ROOT)), module)
        for path in _sources()
        for _line, module in _function_level_imports(ast.parse(path.read_text()))
    }
    new = sorted(found - PENDING_FUNCTION_IMPORTS)
    assert not new, "move these to the top of their module:\n" + "\n".join(map(str, new))


def test_no_private_name_is_imported_from_another_module():
    found = set()
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and _first_party(node.module):
                for alias in node.names:
                    if alias.name.startswith("_") and node.module != _module(path):
                        found.add((str(path.relative_to(ROOT)), f"{node.module}.{alias.name}"))
    new = sorted(found - PENDING_PRIVATE_IMPORTS)
    assert not new, "\n".join(map(str, new))


def test_no_two_modules_share_a_name():
    """``estimation.py`` in two folders for two different things misleads a reader."""
    names = Counter(p.name for p in _sources() if p.name not in ("__init__.py", "__main__.py"))
    assert not [n for n, k in names.items() if k > 1]
