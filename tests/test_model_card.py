"""The model card: its checks, its fields against the training report, its files."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from groundstation.learning.dataset import synthetic_accel_flight
from groundstation.learning.model_card import (
    Check,
    ResidualSlice,
    card_document,
    card_paths,
    card_summary,
    heldout_checks,
    load_card,
    plot_card,
    write_card,
)
from groundstation.learning.train import TrainingConfig, train_knode
from groundstation.models.knode import double_integrator_xdot, save_model

K_THRUST = 0.032 / 0.034
CFG = TrainingConfig(
    model_kind="accel",
    hidden=4,
    epochs=15,
    batch_size=64,
    window_steps=1,
    seed=0,
    lr_final_fraction=0.1,
    weight_decay=1e-3,
    input_scale={"p": 1.0, "v": 1.0, "a": 1.0},
)


def accel_flight(seconds, speed_mps, seed):
    return synthetic_accel_flight(
        duration_s=seconds, speed_mps=speed_mps, thrust_ratio=K_THRUST, seed=seed
    )


def test_checks_compare_value_and_bound():
    assert Check.at_most("a", 0.5, 0.5).passed
    assert not Check.at_most("a", 0.5000001, 0.5).passed
    c = Check.near("slope", -0.05, truth=-0.06, tolerance=0.02, unit="1")
    assert c.passed and c.truth == -0.06 and c.bound == 0.02
    assert not Check.near("slope", -0.03, truth=-0.06, tolerance=0.02).passed
    assert not Check.at_most("nan", float("nan"), 1.0).passed


@pytest.fixture(scope="module")
def card(tmp_path_factory):
    torch.set_num_threads(1)
    train, val = accel_flight(6.0, 0.4, seed=5), accel_flight(4.0, 0.8, seed=6)
    test = accel_flight(4.0, 0.6, seed=7)
    cfg = CFG
    model, report = train_knode(
        train, double_integrator_xdot, cfg, cfg.layout(), validation=val, test=test
    )
    out = tmp_path_factory.mktemp("card")
    path = out / "m.json"
    save_model(model, path)
    x = np.array([1.0, 0, 1, 0, 0.4, 0])
    a_z = np.linspace(-1, 1, 9)
    slices = [
        ResidualSlice(
            "d_z along a_z",
            x,
            np.zeros(3),
            8,
            a_z,
            5,
            "a_z (m/s²)",
            "d_z (m/s²)",
            truth=(K_THRUST - 1) * (a_z + 9.81),
        )
    ]
    slope = float(np.polyfit(a_z, slices[0].learned(model), 1)[0])
    physics = [Check.near("dd_z/da_z", slope, K_THRUST - 1, 0.5, "1", "mass error slope")]
    doc = card_document(
        model,
        report,
        model_file=path.name,
        command="pytest",
        train=train,
        train_source="circle 0.4 m/s",
        validation=val,
        validation_source="circle 0.8 m/s",
        test=test,
        test_source="circle 0.6 m/s",
        physics_checks=physics,
        date_utc="2026-01-01 00:00",
    )
    paths = write_card(path, doc)
    plot_card(
        paths["png"], model, val, state_indices=[3, 5], state_labels=["v_x", "v_z"], slices=slices
    )
    return doc, report, (train, val, test), path


def test_card_carries_the_reports_errors_and_the_datas_hashes(card):
    doc, report, (train, val, test), _ = card
    assert doc["data"]["train"]["sha256"] == train.content_hash()
    assert doc["data"]["validation"]["sha256"] == val.content_hash()
    assert doc["data"]["test"]["sha256"] == test.content_hash()
    assert doc["data"]["validation_is_separate_flight"]
    assert doc["prediction"]["horizon_s"] == pytest.approx(1.0)
    v = doc["prediction"]["validation"]
    assert v["knode"]["multi_step"] == report.knode.multi_step
    assert v["nominal"]["multi_step"] == report.nominal.multi_step
    assert doc["training"]["best_epoch"] == report.best_epoch
    assert doc["training"]["config"]["hidden"] == 4
    # the held-out checks: one per flight and group, ratio = KNODE / nominal, bound 1/2
    names = {c["name"]: c for c in doc["prediction_checks"]}
    assert set(names) == {
        f"{w}_1s_rmse_ratio_{g}" for w in ("validation", "test") for g in ("p", "v")
    }
    c = names["test_1s_rmse_ratio_v"]
    assert c["value"] == pytest.approx(
        report.test_knode.multi_step["v"] / report.test_nominal.multi_step["v"]
    )
    assert c["bound"] == 0.5 and c["passed"] == (c["value"] <= 0.5)
    assert doc["passed"] == all(
        c["passed"] for c in doc["prediction_checks"] + doc["physics_checks"]
    )


def test_card_files_are_written_beside_the_model(card):
    doc, _, _, path = card
    paths = card_paths(path)
    assert paths["json"].name == "m.card.json" and paths["json"].parent == path.parent
    assert load_card(path) == json.loads(json.dumps(doc))
    md = paths["md"].read_text()
    assert "validation | v |" in md and "dd_z/da_z" in md
    png = paths["png"].read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    text = card_summary(doc)
    assert "physics checks:" in text and "dd_z/da_z" in text


def test_heldout_checks_fail_a_model_no_better_than_nominal(card):
    _, report, _, _ = card
    same = dataclasses.replace(report, knode=report.nominal, test_knode=None, test_nominal=None)
    checks = heldout_checks(same)
    assert [c.name for c in checks] == ["validation_1s_rmse_ratio_p", "validation_1s_rmse_ratio_v"]
    assert all(c.value == pytest.approx(1.0) and not c.passed for c in checks)
