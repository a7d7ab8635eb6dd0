"""The model card written beside a trained KNODE model (``docs/learning.md``).

For a model file ``<name>.json`` the card is three files beside it:

- ``<name>.card.json``: the held-out prediction error over the MPC's horizon (1 s) on the
  validation flight (and on a test flight, if any) against the nominal model's, the named
  checks (value, bound, pass), the hashes of the training and validation data, the
  training config, the command that made it and the date;
- ``<name>.card.md``: the same as a short readable summary;
- ``<name>.card.png``: open-loop predictions (nominal and KNODE, 1 s segments started from
  the measured state) against the measurement on the validation flight, and slices of the
  learned residual through chosen points beside the truth's, where the truth is known.

Nothing here is specific to one model: the caller supplies the physics checks and the slices
(the simulation study's in ``groundstation.experiments.knode_sim``, the station's with its
training). :func:`heldout_checks` gives the generic "at most half the nominal's error" checks.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.figure import Figure

from groundstation.learning.dataset import FlightData, make_windows
from groundstation.learning.train import (
    TrainingReport,
    horizon_samples,
    knode_rhs,
    rollout,
)
from groundstation.models.knode import KnodeModel, NumpyResidual, model_nominal_torch

__all__ = [
    "CARD_FORMAT",
    "Check",
    "ResidualSlice",
    "card_document",
    "card_markdown",
    "card_paths",
    "card_summary",
    "heldout_checks",
    "load_card",
    "plot_card",
    "write_card",
]

CARD_FORMAT = "l1-knode-mpc/model-card"
_CARD_VERSION = 1


@dataclass(frozen=True)
class Check:
    """One named check of a model: ``passed`` says whether ``value`` meets ``bound``.

    Without ``truth``: passed iff ``value ≤ bound``. With ``truth``: passed iff
    ``|value − truth| ≤ bound`` (the bound is then a tolerance around the truth).
    """

    name: str
    value: float
    bound: float
    passed: bool
    unit: str = ""
    description: str = ""
    truth: float | None = None

    @classmethod
    def at_most(
        cls, name: str, value: float, bound: float, unit: str = "", description: str = ""
    ) -> Check:
        value = float(value)
        return cls(name, value, float(bound), bool(value <= bound), unit, description)

    @classmethod
    def near(
        cls,
        name: str,
        value: float,
        truth: float,
        tolerance: float,
        unit: str = "",
        description: str = "",
    ) -> Check:
        value, truth = float(value), float(truth)
        ok = bool(abs(value - truth) <= tolerance)
        return cls(name, value, float(tolerance), ok, unit, description, truth)


@dataclass(frozen=True)
class ResidualSlice:
    """``d[output_index]`` as ``ξ[input_index]`` sweeps ``values``, the rest held at (x, u)."""

    name: str
    x: np.ndarray
    u: np.ndarray
    input_index: int
    values: np.ndarray
    output_index: int
    input_label: str
    output_label: str
    truth: np.ndarray | None = None
    """The true residual along the sweep, if known (same length as ``values``)."""

    def learned(self, model: KnodeModel) -> np.ndarray:
        xu = np.tile(np.concatenate([self.x, self.u]), (len(self.values), 1))
        xu[:, self.input_index] = self.values
        n = model.layout.state_dim
        return NumpyResidual(model.layout, model.theta)(xu[:, :n], xu[:, n:])[:, self.output_index]


def heldout_checks(
    report: TrainingReport, groups: Sequence[str] = ("p", "v"), max_ratio: float = 0.5
) -> list[Check]:
    """Held-out horizon RMSE of each group at most ``max_ratio`` of the nominal model's."""
    checks = []
    for where, knode, nominal in (
        ("validation", report.knode, report.nominal),
        ("test", report.test_knode, report.test_nominal),
    ):
        if knode is None or nominal is None:
            continue
        for g in groups:
            ratio = knode.multi_step[g] / nominal.multi_step[g]
            checks.append(
                Check.at_most(
                    f"{where}_{knode.horizon_s:g}s_rmse_ratio_{g}",
                    ratio,
                    max_ratio,
                    "1",
                    f"{where} flight: RMSE of {g} over {knode.horizon_s:g} s open-loop "
                    f"predictions, KNODE / nominal ({knode.multi_step[g]:.3g} / "
                    f"{nominal.multi_step[g]:.3g})",
                )
            )
    return checks


def card_paths(model_path: str | Path) -> dict[str, Path]:
    """``json``, ``md`` and ``png`` paths of the card beside ``model_path``."""
    p = Path(model_path)
    stem = p.with_suffix("")
    return {ext: stem.with_name(f"{stem.name}.card.{ext}") for ext in ("json", "md", "png")}


def _flight_record(data: FlightData | None, source: str) -> dict[str, Any] | None:
    if data is None:
        return None
    return {
        "source": source,
        "sha256": data.content_hash(),
        "samples": len(data),
        "duration_s": float(data.t_s[-1] - data.t_s[0]),
        "sample_period_s": data.dt_s,
    }


def card_document(
    model: KnodeModel,
    report: TrainingReport,
    *,
    model_file: str,
    command: str,
    train: FlightData,
    train_source: str,
    validation: FlightData,
    validation_source: str,
    physics_checks: Sequence[Check],
    prediction_checks: Sequence[Check] | None = None,
    test: FlightData | None = None,
    test_source: str = "",
    notes: Sequence[str] = (),
    date_utc: str | None = None,
) -> dict[str, Any]:
    """The card as a JSON-able dict (see the module docstring)."""
    prediction_checks = (
        list(prediction_checks) if prediction_checks is not None else heldout_checks(report)
    )
    physics_checks = list(physics_checks)
    prediction: dict[str, Any] = {
        "horizon_s": report.knode.horizon_s,
        "validation": {"knode": asdict(report.knode), "nominal": asdict(report.nominal)},
    }
    if report.test_knode is not None:
        prediction["test"] = {
            "knode": asdict(report.test_knode),
            "nominal": asdict(report.test_nominal),
        }
    theta_sha = hashlib.sha256(np.ascontiguousarray(model.theta, dtype="<f8").tobytes())
    return {
        "format": CARD_FORMAT,
        "version": _CARD_VERSION,
        "model": {
            "file": model_file,
            "kind": model.model_kind,
            "layout": asdict(model.layout),
            "theta_sha256": theta_sha.hexdigest(),
            "nominal": model.nominal_description(),
        },
        "date_utc": date_utc or dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M"),
        "command": command,
        "data": {
            "train": _flight_record(train, train_source),
            "validation": _flight_record(validation, validation_source),
            "test": _flight_record(test, test_source),
            "validation_is_separate_flight": report.validation_source == "separate flight",
        },
        "training": {
            "config": model.training.get("config", {}),
            "best_epoch": report.best_epoch,
            "epochs_run": len(report.train_loss),
            "final_train_loss": model.training.get("final_train_loss"),
            "validation_ratio_best": min(report.validation_ratio, default=float("nan")),
            "collection": model.training.get("collection", {}),
        },
        "prediction": prediction,
        "prediction_checks": [asdict(c) for c in prediction_checks],
        "physics_checks": [asdict(c) for c in physics_checks],
        "passed": all(c.passed for c in (*prediction_checks, *physics_checks)),
        "notes": list(notes),
    }


def _check_line(c: dict[str, Any]) -> str:
    mark = "pass" if c["passed"] else "FAIL"
    if c.get("truth") is not None:
        rule = f"truth {c['truth']:.4g} ± {c['bound']:.3g}"
    else:
        rule = f"≤ {c['bound']:.3g}"
    unit = f" {c['unit']}" if c["unit"] and c["unit"] != "1" else ""
    return f"{mark}  {c['name']}: {c['value']:.4g}{unit} ({rule})"


def card_summary(doc: dict[str, Any]) -> str:
    """A few printable lines: the headline errors and every check."""
    pred = doc["prediction"]
    lines = [
        f"model card of {doc['model']['file']} ({doc['date_utc']} UTC): "
        f"{'all checks pass' if doc['passed'] else 'SOME CHECKS FAIL'}",
        f"held-out {pred['horizon_s']:g} s open-loop RMSE on the validation flight "
        f"(KNODE / nominal):",
    ]
    for g, v in pred["validation"]["knode"]["multi_step"].items():
        nom = pred["validation"]["nominal"]["multi_step"][g]
        lines.append(f"  {g:<6}{v:10.3e} / {nom:10.3e}")
    lines.extend("  " + _check_line(c) for c in doc["prediction_checks"])
    lines.append("physics checks:")
    lines.extend("  " + _check_line(c) for c in doc["physics_checks"])
    return "\n".join(lines)


def card_markdown(doc: dict[str, Any]) -> str:
    """The card's readable summary (the ``.card.md`` file)."""
    d, t, pred = doc["data"], doc["training"], doc["prediction"]
    out = [
        f"# Model card: {doc['model']['file']}",
        "",
        f"- Kind: `{doc['model']['kind']}`, {doc['model']['layout']['hidden']} tanh units; "
        f"θ SHA-256 `{doc['model']['theta_sha256'][:16]}…`",
        f"- Made {doc['date_utc']} UTC by `{doc['command']}`",
        f"- Overall: **{'all checks pass' if doc['passed'] else 'some checks fail'}**",
        "",
        "## Data",
        "",
    ]
    for role in ("train", "validation", "test"):
        r = d.get(role)
        if r:
            out.append(
                f"- {role}: {r['source']}; {r['samples']} samples at {r['sample_period_s']:g} s "
                f"({r['duration_s']:.1f} s); SHA-256 `{r['sha256'][:16]}…`"
            )
    if not d["validation_is_separate_flight"]:
        out.append("- validation is the tail of the training flight (a weak check)")
    out += [
        "",
        "## Training",
        "",
        f"- Best validation epoch {t['best_epoch']} of {t['epochs_run']} run; training loss "
        f"there {t['final_train_loss']:.3g}; validation ratio {t['validation_ratio_best']:.3g}",
        "",
        f"## Held-out {pred['horizon_s']:g} s open-loop prediction error (RMSE)",
        "",
        "| flight | group | KNODE | nominal | ratio |",
        "| --- | --- | --- | --- | --- |",
    ]
    for where in ("validation", "test"):
        if where not in pred:
            continue
        k, n = pred[where]["knode"]["multi_step"], pred[where]["nominal"]["multi_step"]
        for g in k:
            out.append(f"| {where} | {g} | {k[g]:.3g} | {n[g]:.3g} | {k[g] / n[g]:.3f} |")
    out += ["", "## Checks", ""]
    out += [f"- {_check_line(c)}: {c['description']}" for c in doc["prediction_checks"]]
    out += [f"- {_check_line(c)}: {c['description']}" for c in doc["physics_checks"]]
    if doc["notes"]:
        out += ["", "## Notes", ""] + [f"- {n}" for n in doc["notes"]]
    return "\n".join(out) + "\n"


def plot_card(
    path: str | Path,
    model: KnodeModel,
    validation: FlightData,
    *,
    state_indices: Sequence[int],
    state_labels: Sequence[str],
    slices: Sequence[ResidualSlice],
    horizon_s: float = 1.0,
    odeint_kwargs: dict[str, Any] | None = None,
    nominal_xdot: Callable | None = None,
) -> None:
    """The card's PNG: 1 s open-loop predictions against measurement, and residual slices.

    Top row: each chosen state of the validation flight, measured, and predicted open loop
    by the nominal model and by the KNODE model from the measured state every ``horizon_s``
    (each segment restarts from the measurement; one rk4 step per sample unless
    ``odeint_kwargs`` says otherwise). Bottom row: the slices, learned (solid)
    and true (dashed, where given).
    """
    f = nominal_xdot or model_nominal_torch(model)
    kw = odeint_kwargs or {"method": "rk4", "options": {"step_size": 1.0}}
    horizon = horizon_samples(validation, horizon_s)
    win = make_windows(validation, horizon + 1, horizon)
    t0 = validation.t_s[win.start_index]
    net = model.residual()
    with torch.no_grad():
        args = (torch.tensor(win.x[:, 0]), torch.tensor(win.u), torch.tensor(win.dt_s), kw)
        pred_nom = rollout(f, *args).numpy()
        pred_kn = rollout(knode_rhs(f, net), *args).numpy()
    t_pred = t0[:, None] + validation.dt_s * np.arange(1, horizon + 1)[None, :]
    n_top, n_bot = len(state_indices), max(len(slices), 1)
    cols = max(n_top, n_bot)
    fig = Figure(figsize=(3.6 * cols, 6.4))  # no pyplot: no global backend or state
    axes = fig.subplots(2, cols, squeeze=False)
    for j, (i, label) in enumerate(zip(state_indices, state_labels, strict=True)):
        ax = axes[0, j]
        ax.plot(validation.t_s, validation.x[:, i], "k", lw=1.2, label="measured")
        for b in range(len(win)):
            ax.plot(
                t_pred[b], pred_nom[b, :, i], "C3--", lw=0.9, label="nominal" if b == 0 else None
            )
            ax.plot(t_pred[b], pred_kn[b, :, i], "C0", lw=0.9, label="KNODE" if b == 0 else None)
        ax.set_xlabel("t (s)")
        ax.set_title(label, fontsize=9)
        if j == 0:
            ax.legend(fontsize=7)
    for j, s in enumerate(slices):
        ax = axes[1, j]
        ax.plot(s.values, s.learned(model), "C0", label="learned")
        if s.truth is not None:
            ax.plot(s.values, s.truth, "k--", label="truth")
        ax.set_xlabel(s.input_label)
        ax.set_ylabel(s.output_label)
        ax.set_title(s.name, fontsize=9)
        if j == 0:
            ax.legend(fontsize=7)
    for row, used in ((0, n_top), (1, len(slices))):
        for j in range(used, cols):
            axes[row, j].axis("off")
    fig.suptitle(f"validation flight: {horizon_s:g} s open-loop predictions; residual slices")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write_card(model_path: str | Path, doc: dict[str, Any]) -> dict[str, Path]:
    """Write the card's JSON and Markdown beside ``model_path`` (the PNG: :func:`plot_card`)."""
    paths = card_paths(model_path)
    paths["json"].write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    paths["md"].write_text(card_markdown(doc))
    return paths


def load_card(model_path: str | Path) -> dict[str, Any]:
    """The card beside ``model_path`` (its JSON); refuses a file that is not a card."""
    path = card_paths(model_path)["json"]
    doc = json.loads(path.read_text())
    if doc.get("format") != CARD_FORMAT or doc.get("version") != _CARD_VERSION:
        raise ValueError(f"{path}: not a model card of version {_CARD_VERSION}")
    return doc
