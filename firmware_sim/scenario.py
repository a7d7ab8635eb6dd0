"""Scenarios: what the world does to the vehicle (``configs/scenarios/<name>.toml``).

A scenario file has a ``name``, an optional ``description``, any number of
``[[disturbance]]`` tables (each with a ``kind`` from
:data:`firmware_sim.disturbances.DISTURBANCES` and that source's own keys) and an optional
``[payload]`` table (:class:`firmware_sim.payload.PayloadSchedule`, pieces as
``[[payload.pieces]]``). Everything is STRICT: an unknown key, a wrong type, a NaN or an
unknown ``kind`` is a :class:`~quadcommon.config.ConfigError` naming the file and key.

Example::

    name = "case1"
    [[disturbance]]
    kind = "roll_moment"        # eq. (roll_dist)
    amplitude_Nm = 5e-4
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic.dataclasses import dataclass as config_dataclass

from firmware_sim.disturbances import DISTURBANCES, Disturbance, DisturbanceSum
from firmware_sim.payload import PayloadSchedule
from quadcommon.config import STRICT, ConfigError, find_config, parse_config

__all__ = ["Scenario", "first_payload_time_s", "load_scenario", "scenario_from_dict"]


@config_dataclass(config=STRICT)
class _ScenarioSchema:
    name: str
    description: str = ""
    payload: PayloadSchedule | None = None


@dataclass(frozen=True)
class Scenario:
    """A named set of disturbance sources and an optional payload schedule."""

    name: str
    """Scenario name (the file's ``name`` key)."""
    disturbance: DisturbanceSum = field(default_factory=DisturbanceSum)
    """Sum of the scenario's sources; ``wrench(t_s, x)`` gives world force and body moment."""
    payload: PayloadSchedule | None = None
    """Slung payload schedule, or None for no payload."""
    description: str = ""
    source: str = ""
    """Where the scenario was read from (a path), for messages and logs."""

    @staticmethod
    def nominal() -> Scenario:
        """No disturbance and no payload (the null scenario)."""
        return Scenario(name="nominal")


def _disturbance_from_tables(tables: Any, source: str) -> DisturbanceSum:
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise ConfigError(
            f"{source}: key 'disturbance': expected an array of tables ([[disturbance]])"
        )
    sources: list[Disturbance] = []
    for i, table in enumerate(tables, start=1):
        kind = table.get("kind")
        if kind not in DISTURBANCES:
            known = ", ".join(sorted(DISTURBANCES))
            raise ConfigError(
                f"{source}: key 'disturbance[{i}].kind': unknown disturbance kind {kind!r} "
                f"(known: {known})"
            )
        sources.append(
            parse_config(table, DISTURBANCES[kind], f"{source} [[disturbance]] #{i} ({kind})")
        )
    return DisturbanceSum(tuple(sources))


def scenario_from_dict(data: dict[str, Any], source: str = "<dict>") -> Scenario:
    """Build a scenario from a mapping laid out like a scenario file."""
    data = dict(data)
    tables = data.pop("disturbance", [])
    disturbance = _disturbance_from_tables(tables, source)
    head = parse_config(data, _ScenarioSchema, source)
    return Scenario(
        name=head.name,
        disturbance=disturbance,
        payload=head.payload,
        description=head.description,
        source=source,
    )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load ``configs/scenarios/<name>.toml`` or a scenario TOML file at a path."""
    path = find_config(name_or_path, "scenarios")
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return scenario_from_dict(data, str(path))


def first_payload_time_s(name_or_path: str | Path) -> float | None:
    """When the scenario's first payload piece attaches, s; None without a scenario or payload."""
    if not name_or_path:
        return None
    sc = load_scenario(name_or_path)
    pieces = getattr(getattr(sc, "payload", None), "pieces", None) or ()
    return min((p.attach_time_s for p in pieces), default=None)
