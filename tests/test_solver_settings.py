"""Solver settings shared by both MPC configs: typed, frozen, documented, unknown keys rejected."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
from pathlib import Path

import pytest
from pydantic import ValidationError

from groundstation.control.accel_mpc import AccelMpcConfig, load_accel_mpc_config
from groundstation.control.mpc import MpcConfig, load_mpc_config
from groundstation.control.solver_settings import SolverSettings
from quadcommon.config import CONFIG_DIR, ConfigError

MPC_CONFIGS = sorted((CONFIG_DIR / "mpc").glob("*.toml"))


def _load(path: Path):
    return (load_accel_mpc_config if path.stem.startswith("accel") else load_mpc_config)(path)


@pytest.mark.parametrize("path", MPC_CONFIGS, ids=lambda p: p.stem)
def test_every_shipped_mpc_config_loads_as_solver_settings(path):
    assert isinstance(_load(path), SolverSettings)


@pytest.mark.parametrize("path", MPC_CONFIGS, ids=lambda p: p.stem)
def test_a_misspelt_solver_key_names_the_file_and_the_key(path, tmp_path):
    """``rti_iterations`` misspelt (or ``budget_s`` where a config has no RTI keys) is an
    error that says where, not a setting silently left at its default."""
    text = path.read_text()
    key = "rti_iterations" if "rti_iterations" in text else "budget_s"
    typo = key.replace("_", "", 1)  # rtiiterations, budgets
    bad = tmp_path / path.name
    bad.write_text(text.replace(f"{key} =", f"{typo} =", 1))
    with pytest.raises(ConfigError) as err:
        _load(bad)
    message = str(err.value)
    assert str(bad) in message
    assert f"key '{typo}': unknown key" in message


@pytest.mark.parametrize("schema", [MpcConfig, AccelMpcConfig])
def test_a_solver_key_the_schema_lacks_is_rejected_in_code_too(schema):
    with pytest.raises(ValidationError, match="qp_solvr"):
        schema(qp_solvr="daqp")


@pytest.mark.parametrize("schema", [MpcConfig, AccelMpcConfig])
def test_settings_are_frozen(schema):
    config = schema()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.rti_iterations = 3  # type: ignore[misc]
    assert dataclasses.replace(config, rti_iterations=3).rti_iterations == 3


def test_both_configs_share_the_solver_fields():
    """Every solver field is declared once, in SolverSettings; the configs add only their
    problem's fields (and the acceleration config three defaults of its own)."""
    solver = {f.name for f in dataclasses.fields(SolverSettings)}
    for schema in (MpcConfig, AccelMpcConfig):
        assert issubclass(schema, SolverSettings)
        assert solver <= {f.name for f in dataclasses.fields(schema)}
    full, accel = MpcConfig(), AccelMpcConfig()
    differ = {name for name in solver if getattr(full, name) != getattr(accel, name)}
    assert differ == {"backend", "budget_s", "qp_backup_solver"}


def _undocumented_fields(cls: type) -> list[str]:
    """Annotated class attributes not followed by a string literal (their docstring)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    missing = []
    for stmt, nxt in zip(body, [*body[1:], None], strict=True):
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
            documented = (
                isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            )
            if not documented:
                missing.append(stmt.target.id)
    return missing


@pytest.mark.parametrize("cls", [SolverSettings, MpcConfig, AccelMpcConfig])
def test_every_setting_is_documented(cls):
    assert _undocumented_fields(cls) == []
    # and the check sees every field of the class body
    names = {f.name for f in dataclasses.fields(cls)}
    own = set(inspect.get_annotations(cls))
    assert own <= names
