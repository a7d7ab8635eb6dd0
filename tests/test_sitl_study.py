"""The SITL physical-experiment study (Figs. 6-8): quick profile, schema, resume, run log."""

from __future__ import annotations

import json
import math

from groundstation.cli import main as gs_main
from groundstation.experiments.results import read_rows
from groundstation.experiments.sitl_study import SITL_COLUMNS, load_sitl_config, run_sitl_study
from quadcommon.config import find_config
from quadcommon.logbook.run import open_run


def test_quick_sitl_study_writes_the_documented_outputs_and_resumes(tmp_path, monkeypatch):
    # The shipped quick profile with two controllers (the first payload attaches at 18.5 s).
    out, logs, quick = tmp_path / "sitl", tmp_path / "logs", tmp_path / "sitl_test.toml"
    original = find_config("sitl", "study").read_text()
    text = original.replace(
        'controllers = ["mpc", "knode_mpc", "l1_mpc", "knode_mpc_online", '
        '"l1_knode_mpc_direct", "l1_knode_mpc_int"]',
        'controllers = ["mpc", "l1_knode_mpc_int"]',
    )
    assert text != original
    quick.write_text(text)
    assert load_sitl_config(quick).controllers == ("mpc", "l1_knode_mpc_int")
    summary = run_sitl_study(out, config=quick, quick=True, jobs=1, progress=False, log_root=logs)
    rows = read_rows(out / "flights.csv", SITL_COLUMNS)
    assert {r["controller"] for r in rows} == {"mpc", "l1_knode_mpc_int"}
    assert len(rows) == 2
    per = summary["experiments"]["payload"]["controllers"]
    assert per["l1_knode_mpc_int"]["median_rmse_m"] < per["mpc"]["median_rmse_m"]
    assert math.isfinite(per["mpc"]["mean_max_height_drop_m"])
    assert (out / "fig6_height.png").stat().st_size > 10_000
    assert (out / "fig7_rmse_box.png").stat().st_size > 10_000
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    (run_dir,) = list(logs.iterdir())
    run = open_run(run_dir)
    assert len(run["/study/flights"]) == 2 and run.manifest["kind"] == "study"
    # Resume: nothing left to fly (a flight would take seconds; this is instant).
    monkeypatch.setattr(
        "groundstation.experiments.sitl_study.sitl_flight",
        lambda *a, **k: (_ for _ in ()).throw(AssertionError("flew again")),
    )
    run_sitl_study(out, config=quick, quick=True, jobs=1, progress=False, log_root=None)
    assert len(read_rows(out / "flights.csv", SITL_COLUMNS)) == 2


def test_study_hil_is_a_deprecated_alias_of_study_sitl(monkeypatch, capsys):
    """``study hil`` runs the same study as ``study sitl`` and says that the name is going."""
    calls = []

    def fake_study(out, **kw):
        calls.append((out, kw))
        return {"experiments": {}}

    monkeypatch.setattr("groundstation.cli.station_commands.run_sitl_study", fake_study)
    for name in ("sitl", "hil"):
        assert gs_main(["study", name, "--out", f"out_{name}", "--quick", "--runs", "2"]) == 0
        err = capsys.readouterr().err
        assert ("deprecated" in err) == (name == "hil")
    assert [kw for _, kw in calls] == [dict(config="sitl", runs=2, quick=True, jobs=None)] * 2
    assert [out for out, _ in calls] == ["out_sitl", "out_hil"]
