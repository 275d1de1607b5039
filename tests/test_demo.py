"""``lfwd demo``: the whole story on built-in defaults, with no input files."""
from __future__ import annotations

import json

from lfwd_jax.cli import main


def test_demo_writes_its_figures_and_recovers_the_soil(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for step in ("1. The standard test", "2. A realistic record", "3. Back-calculation", "4. Monte Carlo", "Wrote"):
        assert step in text
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["demo_record.csv", "simulation.png", "simulation.json", "fit.png", "fit.json",
                            "montecarlo.png", "montecarlo.csv", "demo.json"])
    doc = json.loads((out / "demo.json").read_text())
    fit = doc["fit"]
    assert fit["converged"]
    for k, v in doc["truth"].items():
        lo, hi = fit["ci95"][k]
        assert abs(fit["parameters"][k] / v - 1) < 0.03
        assert lo < fit["parameters"][k] < hi
    assert doc["montecarlo"]["count"] == 2000
    assert 20 < doc["montecarlo"]["outputs"]["Evd_MN_m2"]["p50"] < 120


def test_demo_refuses_a_file_as_folder(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    assert main(["demo", "--out", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lfwd: error: --out:") and len(err.strip().splitlines()) == 1
