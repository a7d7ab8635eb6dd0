"""Typed configuration: TOML files loaded into frozen, validated dataclasses.

Every schema is a ``pydantic`` dataclass declared with :data:`STRICT`, so an unknown key, a
missing required key, a wrong type (``"1.0"`` for a number) or a non-finite number is an
error. :func:`load_toml` turns pydantic's report into a :class:`ConfigError` that names the
file, the key and what was expected.
"""

from __future__ import annotations

import json
import tomllib
from importlib.resources import files
from pathlib import Path
from typing import Any, TypeVar

from pydantic import ConfigDict, TypeAdapter, ValidationError

__all__ = ["CONFIG_DIR", "STRICT", "ConfigError", "find_config", "load_toml", "parse_config"]

T = TypeVar("T")

#: pydantic settings shared by every schema: reject unknown keys, NaN/inf and type coercion.
STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True, frozen=True)

#: The shipped configs: the repository's ``configs/``, installed as the package
#: ``quadcommon.configs`` (docs/architecture.md), so a wheel finds them as an editable install does.
CONFIG_DIR = Path(str(files("quadcommon.configs")))


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or invalid; the message says where."""


def _describe(err: dict[str, Any]) -> str:
    key = ".".join(str(part) for part in err["loc"]) or "<top level>"
    if err["type"] == "unexpected_keyword_argument" or err["type"] == "extra_forbidden":
        return f"key '{key}': unknown key (check its spelling against the schema)"
    if err["type"] == "missing":
        return f"key '{key}': required key is missing"
    got = err.get("input")
    got_text = "" if isinstance(got, dict) else f", got {got!r}"
    return f"key '{key}': {err['msg'].lower()}{got_text}"


def parse_config(data: dict[str, Any], schema: type[T], source: str) -> T:
    """Validate a mapping (already read from ``source``) against ``schema``."""
    try:
        # Going through JSON lets strict mode accept arrays for tuples and tables for
        # dataclasses while still refusing "1.0" for a float.
        text = json.dumps(data, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: unsupported value ({exc})") from None
    try:
        return TypeAdapter(schema).validate_json(text, strict=True)
    except ValidationError as exc:
        problems = "; ".join(_describe(e) for e in exc.errors())
        raise ConfigError(f"{source}: {problems}") from None


def find_config(name_or_path: str | Path, kind: str) -> Path:
    """Resolve a config given as a path (which always wins) or as the bare name of a shipped
    config, ``<CONFIG_DIR>/<kind>/<name>.toml``."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError(f"{path}: no such config file")
        return path
    candidate = CONFIG_DIR / kind / f"{name_or_path}.toml"
    if not candidate.is_file():
        available = sorted(p.stem for p in (CONFIG_DIR / kind).glob("*.toml"))
        raise ConfigError(
            f"no {kind} config named '{name_or_path}' (looked for {candidate}); "
            f"available: {', '.join(available) or 'none'}"
        )
    return candidate


def load_toml(path: str | Path, schema: type[T], *, section: str | None = None) -> T:
    """Read a TOML file (optionally one of its top-level tables) into ``schema``."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    source = str(path)
    if section is not None:
        if section not in data:
            raise ConfigError(f"{path}: key '{section}': required table is missing")
        data = data[section]
        source = f"{path} [{section}]"
    return parse_config(data, schema, source)
