"""The ``lfwd fit`` command line: outputs, JSON keys, batches, and one-line errors for bad input.

Runs go through ``lfwd_jax.cli.main`` in-process (no interpreter start per run; compiled programs come from
the run's shared compilation cache, tests/conftest.py), and one bad record through a real subprocess to
check that no traceback reaches the user.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import lfwd_jax as lf
from lfwd_jax.cli import main
from records_ref import device_chain, reference_record

SCENARIO = Path(__file__).resolve().parents[1] / "examples" / "standard_test.toml"
TRUTH = lf.SawToothNearField(E_dyn_l=6e7, E_dyn_u=1.4e8, K_p=1.0e8)
JSON_KEYS = ("parameters", "ci95", "correlation", "rms_residual_m_s2", "r_squared", "impact_time_s", "converged",
             "iterations", "warnings")


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    d = tmp_path_factory.mktemp("records")
    for i in range(3):
        reference_record(TRUTH, fs=5_000, impact_time=2.7e-3 + 0.4e-3 * i, seed=40 + i).write(d / f"site{i}.csv")
    return d


def _run(argv, capsys):
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors (our parser's: one line, status 2)
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err


def test_fit_one_record_writes_json_and_plot(records, tmp_path, capsys):
    js, fig = tmp_path / "out" / "fit.json", tmp_path / "out" / "fit.png"
    rc, out, err = _run(["fit", str(records / "site0.csv"), "--scenario", str(SCENARIO), "--fit", "E_dyn_l,E_dyn_u,K_p",
                         "--json", str(js), "--plot", str(fig)], capsys)
    assert rc == 0, err
    doc = json.loads(js.read_text())
    for k in JSON_KEYS:
        assert k in doc
    assert doc["converged"] is True
    assert set(doc["parameters"]) == {"E_dyn_l", "E_dyn_u", "K_p"}
    for k, (lo, hi) in doc["ci95"].items():
        assert lo < doc["parameters"][k] < hi
    assert abs(doc["parameters"]["E_dyn_l"] / TRUTH.E_dyn_l - 1) < 0.01
    assert doc["correlation"]["E_dyn_l"]["E_dyn_l"] == pytest.approx(1.0)
    # the fitted model's test figures with their intervals (checked against the reference solver in test_fit.py)
    ev = doc["evaluation"]
    assert ev["Evd_MN_m2"] == pytest.approx(22.5 / ev["s_max_mm"], rel=1e-12)  # 1.5 r sigma / s_max
    for k in ("s_max_mm", "Evd_MN_m2", "s_over_v_ms"):
        assert ev["ci95"][k][0] < ev[k] < ev["ci95"][k][1]
    assert fig.stat().st_size > 10_000
    assert "E_dyn_l" in out and "95% interval" in out and f"Evd = {ev['Evd_MN_m2']:.4g} [" in out


def test_fit_batch_writes_a_list_a_table_and_one_json_per_record(records, tmp_path, capsys):
    (records / "broken.csv").write_text("time_s,plate_velocity_m_s\n0,1\n1e-4,2\n")
    files = [str(records / n) for n in ("site0.csv", "site1.csv", "site2.csv", "broken.csv")]
    js, table, outdir = tmp_path / "all.json", tmp_path / "summary.csv", tmp_path / "per_record"
    rc, out, err = _run(["fit", *files, "--scenario", str(SCENARIO), "--json", str(js), "--summary", str(table),
                         "--out-dir", str(outdir), "-q"], capsys)
    assert rc == 3  # one record failed; the others are still fitted
    assert "1 of 4 records failed (see the summary CSV)" in err
    docs = json.loads(js.read_text())
    assert [d["converged"] for d in docs] == [True, True, True, False]
    assert "too short" in docs[3]["error"]
    assert sorted(p.name for p in outdir.iterdir()) == ["broken.json", "site0.json", "site1.json", "site2.json", "summary.csv"]
    rows = table.read_text(encoding="utf-8").splitlines()
    assert rows[0].startswith("record,status") and len(rows) == 5
    header = rows[0].split(",")
    unit = header.index("rms_residual_unit")
    assert header[unit - 1] == "rms_residual" and [r.split(",")[unit] for r in rows[1:4]] == ["m/s²"] * 3
    evd = header.index("Evd_MN_m2")
    assert header[evd + 1: evd + 3] == ["Evd_MN_m2_ci95_low", "Evd_MN_m2_ci95_high"]
    assert [float(r.split(",")[evd]) for r in rows[1:4]] == pytest.approx([d["evaluation"]["Evd_MN_m2"] for d in docs[:3]])
    assert rows[4].split(",")[evd] == ""  # the broken record has none


def test_fit_keywords_are_checked_and_a_band_limit_object_is_taken(tmp_path):
    """A misspelt keyword of lf.fit names fit() and the allowed keywords (not an internal function); a
    sensor.BandLimit is taken for band_limit with its order, as by synthetic_record, whose record then
    equals the one filtered by the (low, high) pair."""
    from lfwd_jax.inverse import prepare

    rec = reference_record(TRUTH, fs=5_000, seed=40)
    with pytest.raises(TypeError, match=r"^fit\(\) got an unexpected keyword argument 'windw'; allowed: .*window"):
        lf.fit(rec, soil=TRUTH, windw=0.04)
    with pytest.raises(TypeError, match=r"^fit_many\(\) got an unexpected keyword argument 'chanel'"):
        lf.fit_many([rec], soil=TRUTH, chanel="plate_velocity_m_s")
    p = prepare(rec, soil=TRUTH, band_limit=lf.BandLimit(8.0, 100.0, order=3))
    assert p.spec.band == (8.0, 100.0) and p.spec.band_order == 3
    with pytest.raises(lf.ParameterError, match="^band_limit: a BandLimit of a fit needs both corners"):
        prepare(rec, soil=TRUTH, band_limit=lf.BandLimit(None, 100.0))
    a = lf.synthetic_record(TRUTH, band_limit=lf.BandLimit(8.0, 100.0), noise=0.0, duration=0.05)
    b = lf.synthetic_record(TRUTH, band_limit=(8.0, 100.0), noise=0.0, duration=0.05)
    np.testing.assert_array_equal(a.channel("plate_acceleration_m_s2"), b.channel("plate_acceleration_m_s2"))
    assert a.metadata["band_limit_hz"] == "8, 100"
    # another order: filtered so, and said so in the metadata, which a fit of the record then models
    raw = lf.synthetic_record(TRUTH, noise=0.0, duration=0.05)
    c = lf.synthetic_record(TRUTH, band_limit=lf.BandLimit(4.0, 150.0, order=4), noise=0.0, duration=0.05)
    x = raw.channel("plate_acceleration_m_s2")
    np.testing.assert_allclose(c.channel("plate_acceleration_m_s2"), device_chain(x, raw.fs, 4.0, 150.0, 4),
                               rtol=0, atol=1e-9 * np.max(np.abs(x)))
    assert c.metadata["band_limit_hz"] == "4, 150" and c.metadata["band_order"] == "4" and c.band_order == 4
    assert prepare(c, soil=TRUTH).spec.band_order == 4
    assert prepare(c, soil=TRUTH, band_order=3).spec.band_order == 3  # the argument over the metadata
    assert prepare(c, soil=TRUTH, band_limit=(8.0, 100.0)).spec.band_order == 4  # the record's filter's order
    assert prepare(a, soil=TRUTH).spec.band_order == 2 and "band_order" not in a.metadata
    with pytest.raises(lf.ParameterError, match=r"^band_order: must be an integer in \[1, 8\], got 9"):
        prepare(c, soil=TRUTH, band_order=9)
    with pytest.raises(lf.ParameterError, match="^band_order: is 2, but the BandLimit given as band_limit has order 3"):
        prepare(c, soil=TRUTH, band_limit=lf.BandLimit(8.0, 100.0, order=3), band_order=2)
    with pytest.raises(lf.ParameterError, match="^band_limit: a BandLimit here needs both corners"):
        lf.synthetic_record(TRUTH, band_limit=lf.BandLimit(None, 100.0, order=4))


def test_fit_models_the_band_order_the_command_line_gives(tmp_path, capsys):
    """A reference-solver record through scipy's 4-150 Hz sections of order 4 (1 % sensor noise before the
    filter), its metadata naming the corners only: ``--band-order 4`` fits it to the noise, and the JSON says
    which order was modelled. Modelled as the default order 2, the same fit ends at R^2 0.974 (measured), so
    the option is what gets it right."""
    raw = reference_record(TRUTH, fs=5_000, impact_time=2.9e-3, seed=41, offset=0.0, noise=0.01)
    x = device_chain(raw.channel("plate_acceleration_m_s2"), raw.fs, 4.0, 150.0, 4)
    path = tmp_path / "order4.csv"
    lf.Record(raw.time, {"plate_acceleration_m_s2": x}, name="order4", metadata={"band_limit_hz": "4, 150"}).write(path)
    js = tmp_path / "fit.json"
    rc, out, err = _run(["fit", str(path), "--scenario", str(SCENARIO), "--band-order", "4", "--json", str(js), "-q"], capsys)
    assert rc == 0, err
    doc = json.loads(js.read_text())
    assert doc["converged"] is True and doc["band_order"] == 4 and doc["band_limit_hz"] == [4.0, 150.0]
    assert doc["r_squared"] > 0.9999, doc["r_squared"]
    for k, (lo, hi) in doc["ci95"].items():
        assert lo < getattr(TRUTH, k) < hi, (k, lo, hi)


BAD_RECORDS = {
    "missing_column": ("time_s,acc\n" + "".join(f"{k * 1e-4},0\n" for k in range(400)), "no channel column"),
    "misnamed_column": ("time_s,plate_acceleration\n" + "".join(f"{k * 1e-4},0\n" for k in range(400)), "no channel column"),
    "nan": ("time_s,plate_acceleration_m_s2\n" + "".join(f"{k * 1e-4},{'nan' if k == 50 else 0}\n" for k in range(400)), "NaN"),
    "inf": ("time_s,plate_acceleration_m_s2\n" + "".join(f"{k * 1e-4},{'inf' if k == 50 else 0}\n" for k in range(400)), "NaN or inf"),
    "not_increasing": ("time_s,plate_acceleration_m_s2\n" + "".join(f"{(k if k != 30 else 28) * 1e-4},0\n" for k in range(400)), "must increase"),
    "not_uniform": ("time_s,plate_acceleration_m_s2\n" + "".join(f"{(k + (0.3 if k > 200 else 0)) * 1e-4},0\n" for k in range(400)), "uniformly sampled"),
    "too_short": ("time_s,plate_acceleration_m_s2\n" + "".join(f"{k * 1e-4},{k}\n" for k in range(100)), "too short"),
    "empty": ("", "empty"),
    "comments_only": ("# just a comment\n", "empty"),
    "rate_too_low": ("time_s,plate_acceleration_m_s2\n" + "".join(f"{k * 2e-3},0\n" for k in range(100)), "below the 1000 Hz"),
    "not_a_number": ("time_s,plate_acceleration_m_s2\n0,1\n1e-4,abc\n", "not a number"),
    "digit_groups": ("time_s,plate_acceleration_m_s2\n0,1\n1e-4,1_000\n", "not a number: '1_000'"),
    "flat": ("time_s,plate_acceleration_m_s2\n" + "".join(f"{k * 1e-4},0\n" for k in range(400)), "no impact"),
    "duplicate_column": ("time_s,plate_acceleration_m_s2,plate_acceleration_m_s2\n"
                         + "".join(f"{k * 1e-4},{k % 7},{2 * (k % 7)}\n" for k in range(400)), "more than once"),
    "band_above_nyquist": ("# band_limit_hz = 8, 6000\ntime_s,plate_acceleration_m_s2\n"
                           + "".join(f"{k * 1e-4},{(k % 50) * (k < 100)}\n" for k in range(400)), "below fs/2 = 5000 Hz"),
    "band_order_not_integer": ("# band_limit_hz = 8, 100\n# band_order = 4.5\ntime_s,plate_acceleration_m_s2\n"
                               + "".join(f"{k * 1e-4},{(k % 50) * (k < 100)}\n" for k in range(400)),
                               "band_order: must be an integer in [1, 8], got '4.5'"),
    "band_order_alone": ("# band_order = 4\ntime_s,plate_acceleration_m_s2\n"
                         + "".join(f"{k * 1e-4},{(k % 50) * (k < 100)}\n" for k in range(400)), "given without band_limit_hz"),
}


@pytest.mark.parametrize("case", sorted(BAD_RECORDS))
def test_bad_record_is_one_line_error_and_no_output(case, tmp_path, capsys):
    text, expect = BAD_RECORDS[case]
    rec = tmp_path / f"{case}.csv"
    rec.write_text(text)
    js = tmp_path / "out.json"
    rc, out, err = _run(["fit", str(rec), "--scenario", str(SCENARIO), "--json", str(js)], capsys)
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("lfwd: error: "), err
    assert expect in err, err
    assert f"{case}.csv" in err
    assert not js.exists()


@pytest.mark.parametrize("argv, expect", [
    (["--fit", "E_dyn_l,E_dyn_x"], "unknown parameter 'E_dyn_x'"),
    (["--fit", "K_p"], "soil model 'sawtooth' has no parameter 'K_p'"),
    (["--fit", ""], "--fit"),
    (["--channel", "plate_jerk"], "--channel: must be one of"),
    (["--band-limit", "100,8"], "--band-limit"),
    (["--band-limit", "8"], "--band-limit"),
    (["--drop", "4"], "--drop"),
    (["--window", "0.001"], "--window: must be in [0.01, 5] s"),
    (["--window", "10"], "--window: must be in [0.01, 5] s"),
    (["--starts", "0"], "--starts: must be an integer in [1, 4096]"),
    (["--model", "cone"], "--model: cannot be given with --scenario"),
    (["--band-limit", "8,100", "--no-band-limit"], "not allowed with argument"),
    (["--joint", "--drop", "0"], "--drop: cannot be given with --joint"),
    (["--band-order", "9"], "--band-order: must be an integer in [1, 8], got 9"),
    (["--band-order", "two"], "--band-order: must be an integer in [1, 8], got 'two'"),
    (["--band-order", "4", "--no-band-limit"], "--band-order: cannot be given with --no-band-limit"),
])
def test_bad_arguments_are_one_line_errors(argv, expect, records, tmp_path, capsys):
    scen = tmp_path / "sawtooth.toml"
    scen.write_text('[soil]\nmodel = "sawtooth"\nE_dyn_l = 8e7\nE_dyn_u = 1.6e8\n')
    js = tmp_path / "out.json"
    rc, out, err = _run(["fit", str(records / "site0.csv"), "--scenario", str(scen), "--json", str(js), *argv], capsys)
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and expect in err, err
    assert not js.exists()


def test_a_bad_band_order_fails_a_batch_once_before_any_record(records, tmp_path, capsys):
    """A setting that does not depend on a record is bad input (one line, status 2, no summary), not a failure
    of every record of the batch (status 3 with a summary of failures, as until 2026-12-24)."""
    table = tmp_path / "summary.csv"
    files = [str(records / n) for n in ("site0.csv", "site1.csv")]
    rc, out, err = _run(["fit", *files, "--scenario", str(SCENARIO), "--band-order", "9", "--summary", str(table)], capsys)
    assert rc == 2, err
    assert err.strip() == "lfwd: error: --band-order: must be an integer in [1, 8], got 9"
    assert not table.exists()


def test_no_traceback_in_a_real_process(tmp_path):
    rec = tmp_path / "r.csv"
    rec.write_text("time_s,plate_acceleration_m_s2\n0,1\n0.0001,nan\n")
    p = subprocess.run([sys.executable, "-m", "lfwd_jax.cli", "fit", str(rec), "--scenario", str(SCENARIO)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and p.stderr.count("\n") == 1, p.stderr
    assert "NaN" in p.stderr


def test_a_record_built_in_python_obeys_the_file_rules():
    """lf.Record(...) is validated like a file: a NaN used to reach the fit as "holds no impact"."""
    t = np.arange(1000) / 5_000.0
    x = np.sin(100.0 * t)
    x[5] = np.nan
    with pytest.raises(lf.RecordError, match=r"plate_acceleration_m_s2: holds NaN or inf values \(first at sample 5"):
        lf.Record(time=t, channels={"plate_acceleration_m_s2": x})
    with pytest.raises(lf.RecordError, match="one value per time sample"):
        lf.Record(time=t, channels={"plate_acceleration_m_s2": x[:10]})
    with pytest.raises(lf.RecordError, match="unknown channel columns"):
        lf.Record(time=t, channels={"acceleration": np.zeros(1000)})
    with pytest.raises(lf.RecordError, match="below the 1000 Hz minimum"):
        lf.Record(time=10 * t, channels={"plate_acceleration_m_s2": np.zeros(1000)})
    with pytest.raises(lf.RecordError, match="time_s: must be 1-D"):
        lf.Record(time=t[None, :], channels={"plate_acceleration_m_s2": np.zeros(1000)})
    rec = lf.Record(time=list(t), channels={"plate_velocity_m_s": list(np.zeros(1000))})
    assert rec.channels["plate_velocity_m_s"].dtype == np.float64 and rec.fs == pytest.approx(5_000.0)


def test_records_of_one_rate_share_one_fit_program():
    """The same 5 kHz stamps made two ways: k / 5000 has a mean interval of 1.9999999999999998e-4 s, k * 2e-4
    (and an offset start) of 2e-4 s. The fit's setting (inverse.Spec, the key of its compiled program) is the
    same for both, so a survey of such records compiles one fit, not one per round-off of the stamps."""
    k = np.arange(250)
    x = np.zeros(250)
    x[60:120] = np.sin(np.linspace(0.0, np.pi, 60)) * 400.0
    stamps = [k / 5_000.0, k * 2e-4, 0.5 + k * 2e-4]
    assert len({float((t[-1] - t[0]) / (len(t) - 1)) for t in stamps}) > 1  # the raw means differ in the last bits
    recs = [lf.Record(time=t, channels={"plate_acceleration_m_s2": x}) for t in stamps]
    assert {r.dt for r in recs} == {2e-4} and {r.fs for r in recs} == {5_000.0}
    specs = {lf.inverse.prepare(r, soil=TRUTH).spec for r in recs}
    assert len(specs) == 1 and type(next(iter(specs)).n) is int


def test_record_round_trip(tmp_path):
    rec = lf.Record(time=np.arange(300) / 10_000.0, channels={"plate_acceleration_m_s2": np.sin(np.arange(300.0))},
                    metadata={"band_limit_hz": "8, 100"})
    rec.write(tmp_path / "r.csv")
    back = lf.read_record(tmp_path / "r.csv")
    np.testing.assert_array_equal(back.channels["plate_acceleration_m_s2"], rec.channels["plate_acceleration_m_s2"])
    assert back.fs == pytest.approx(10_000.0)
    assert back.band_limit == (8.0, 100.0)
    # the same file as a spreadsheet saves it: a UTF-8 byte-order mark and CRLF line ends
    text = (tmp_path / "r.csv").read_text()
    (tmp_path / "excel.csv").write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    excel = lf.read_record(tmp_path / "excel.csv")
    np.testing.assert_array_equal(excel.channels["plate_acceleration_m_s2"], rec.channels["plate_acceleration_m_s2"])
    assert excel.band_limit == (8.0, 100.0)  # the metadata line right after the mark is read too
    # spreadsheets of locales with a decimal comma separate the fields by semicolons (or tabs)
    lines = text.splitlines()
    body = [ln for ln in lines if not ln.startswith("#")]
    for sep in (";", "\t"):
        local = [ln for ln in lines if ln.startswith("#")] + [ln.replace(",", sep) for ln in body[:1]] + [
            sep.join(cell.replace(".", ",") for cell in ln.split(",")) for ln in body[1:]]
        (tmp_path / "local.csv").write_text("\n".join(local) + "\n")
        other = lf.read_record(tmp_path / "local.csv")
        np.testing.assert_array_equal(other.channels["plate_acceleration_m_s2"], rec.channels["plate_acceleration_m_s2"])
        np.testing.assert_array_equal(other.time, back.time)
        assert other.band_limit == (8.0, 100.0)
    # a comma in a comma-separated file is no decimal comma: the row has a field too many
    (tmp_path / "mixed.csv").write_text("time_s,plate_acceleration_m_s2\n0,1,5\n")
    with pytest.raises(lf.RecordError, match="data row 1 .* has 3 fields, the header has 2"):
        lf.read_record(tmp_path / "mixed.csv")


def _in_units(rec, time_column, column, factor, sep=","):
    """The CSV text of a one-channel record with its time in ``time_column`` and its channel as ``column``, the
    SI values divided by ``factor`` (with sep ";" written with decimal commas, as such spreadsheets do)."""
    si = lf.records.si_column(column)
    scale = 1e3 if time_column == "time_ms" else 1.0
    rows = [f"{t * scale!r}{sep}{x / factor!r}" for t, x in zip(rec.time.tolist(), rec.channels[si].tolist())]
    if sep != ",":
        rows = [r.replace(".", ",") for r in rows]
    return "# band_limit_hz = 8, 100\n" + f"{time_column}{sep}{column}\n" + "\n".join(rows) + "\n"


@pytest.mark.parametrize("column, factor", [("plate_acceleration_g", 9.80665), ("plate_velocity_mm_s", 1e-3),
                                            ("plate_displacement_mm", 1e-3), ("buffer_force_kN", 1e3)])
def test_a_record_in_the_units_of_a_device_export_is_read_in_si(column, factor, tmp_path):
    """time_ms, plate_acceleration_g (standard gravity), plate_velocity_mm_s, plate_displacement_mm and
    buffer_force_kN are converted on reading: the record, and the data the fit is given, equal those of the
    SI file to round-off; a fit may name the channel by the file's column."""
    si = lf.records.si_column(column)
    ref = reference_record(TRUTH, fs=5_000, impact_time=2.7e-3, seed=40, channels=(si,))
    ref.write(tmp_path / "si.csv", comments={"band_limit_hz": "8, 100"})
    (tmp_path / "export.csv").write_text(_in_units(ref, "time_ms", column, factor, sep=";"))
    a, b = lf.read_record(tmp_path / "si.csv", require=None), lf.read_record(tmp_path / "export.csv", require=None)
    assert list(b.channels) == [si] and b.band_limit == a.band_limit == (8.0, 100.0)
    np.testing.assert_allclose(b.time, a.time, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b.channels[si], a.channels[si], rtol=1e-15, atol=0)
    assert b.channels[si].max() > 1e-9 and a.fs == pytest.approx(b.fs, rel=1e-12)
    if si == "buffer_force_N":
        return  # the buffer force alone is no motion channel to fit
    from lfwd_jax import inverse
    p, q = (inverse.prepare(tmp_path / f, lf.load(SCENARIO), channel=c)
            for f, c in (("si.csv", si), ("export.csv", column)))
    assert q.channel == si and q.band == p.band
    np.testing.assert_allclose(q.data, p.data, rtol=1e-14, atol=1e-14 * np.max(np.abs(p.data)))
    np.testing.assert_array_equal(q.mask, p.mask)


@pytest.mark.parametrize("text, expect", [
    ("time_ms,plate_acceleration_g,plate_acceleration_m_s2\n0,1,2\n",
     "has both plate_acceleration_g and plate_acceleration_m_s2, the same quantity in two units; keep one"),
    ("time_ms,time_s,plate_acceleration_g\n0,1,2\n", "has both time_ms and time_s"),
    ("t_ms,plate_acceleration_g\n0,1\n", "has no 'time_s' (or 'time_ms') column"),
    ("time_ms,plate_acceleration_G\n0,1\n", "(or in other units: plate_acceleration_g, plate_velocity_mm_s"),
    ("time_ms,plate_acceleration_g\n0,1\n0.2,nan\n0.4,1\n", "plate_acceleration_g: holds NaN or inf values "
     "(first at sample 1, t = 0.0002 s) (converted to plate_acceleration_m_s2)"),
    ("time_ms,plate_acceleration_g\n0,1\n0.2,x\n", "plate_acceleration_g: data row 2 (line 3 of the file) is not a number: 'x'"),
    ("time_ms,plate_velocity_mm_s\n" + "".join(f"{2 * i},{i}\n" for i in range(20)),
     "time_ms: sampling rate 500 Hz is below the 1000 Hz minimum (converted to time_s)"),
])
def test_a_bad_record_in_other_units_names_the_files_column(text, expect, tmp_path, capsys):
    (tmp_path / "r.csv").write_text(text)
    js = tmp_path / "out.json"
    rc, out, err = _run(["fit", str(tmp_path / "r.csv"), "--scenario", str(SCENARIO), "--json", str(js)], capsys)
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and expect in err and "record r.csv" in err, err
    assert not js.exists()


def test_a_record_built_in_python_says_to_give_si_values():
    t = np.arange(1000) / 5_000.0
    with pytest.raises(lf.RecordError, match=r"plate_acceleration_g: give its values in SI as plate_acceleration_m_s2"):
        lf.Record(time=t, channels={"plate_acceleration_g": np.zeros(1000)})


@pytest.mark.parametrize("section, expect", [
    ("bogus = 3", "fit.bogus: unknown key"),
    ('parameters = "E_dyn_l,E_dyn_x"', "unknown parameter 'E_dyn_x'"),
    ("parameters = 5", "fit.parameters"),
    ("window = -1", "fit.window"),
    ('band_limit = [8]', "fit.band_limit"),
    ('band_limit = [100.0, 8.0]', "fit.band_limit: must satisfy 0 < low < high"),
    ('parameters = ["E_dyn_l", "Kp"]', "fit.parameters: unknown parameter 'Kp'"),
    ('channel = "plate_accel"', "fit.channel: must be one of"),
    ("starts = 5000", "fit.starts: must be an integer in [1, 4096]"),
    ("dt_max = 0", "fit.dt_max: must be a number in [1e-6, 1e-3] s"),
    ("joint = 1", "fit.joint"),
    ("band_order = 0", "fit.band_order: must be an integer in [1, 8], got 0"),
    ("band_order = 2.5", "fit.band_order: must be an integer in [1, 8], got 2.5"),
])
def test_bad_fit_section_is_a_one_line_error(section, expect, records, tmp_path, capsys):
    scen = tmp_path / "s.toml"
    scen.write_text(f'[soil]\nmodel = "sawtooth"\nE_dyn_l = 8e7\nE_dyn_u = 1.6e8\n[fit]\n{section}\n')
    js = tmp_path / "out.json"
    rc, out, err = _run(["fit", str(records / "site0.csv"), "--scenario", str(scen), "--json", str(js)], capsys)
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and expect in err, err
    assert not js.exists()


def test_fit_section_gives_defaults_that_options_override(tmp_path):
    """The scenario's [fit] section sets the fit's options (inverse.fit_options, which fit and fit_many
    apply); the command line overrides them; given by neither, prepare's default holds."""
    import inspect

    from lfwd_jax import inverse
    from lfwd_jax.cli import build_parser
    from lfwd_jax.cli import _fit_kwargs as given
    from lfwd_jax.scenario import load

    def _fit_kwargs(args, scen):
        return inverse.fit_options(scen, given(args))[0]

    window_default = inspect.signature(inverse.prepare).parameters["window"].default

    scen = tmp_path / "s.toml"
    scen.write_text('[soil]\nmodel = "sawtooth"\nE_dyn_l = 8e7\nE_dyn_u = 1.6e8\n'
                    '[fit]\nparameters = ["E_dyn_l"]\nwindow = 0.03\nband_limit = false\nstarts = 8\ndt_max = 5e-5\n')
    s = load(scen)
    args = build_parser().parse_args(["fit", "r.csv", "--scenario", str(scen)])
    kw = _fit_kwargs(args, s)
    assert kw["parameters"] == "E_dyn_l" and kw["window"] == 0.03 and kw["band_limit"] is None
    assert kw["starts"] == 8 and kw["dt_max"] == 5e-5
    args = build_parser().parse_args(["fit", "r.csv", "--scenario", str(scen), "--fit", "E_dyn_l,E_dyn_u",
                                      "--window", "0.05", "--band-limit", "8,100"])
    kw = _fit_kwargs(args, s)
    assert kw["parameters"] == "E_dyn_l,E_dyn_u" and kw["window"] == 0.05 and kw["band_limit"] == (8.0, 100.0)
    args = build_parser().parse_args(["fit", "r.csv"])  # no scenario: the built-in defaults
    kw = _fit_kwargs(args, None)
    assert kw.get("window", window_default) == 0.04 and "parameters" not in kw and "band_limit" not in kw


def test_rounded_time_stamps_and_a_latin_1_comment_are_read(tmp_path):
    """A logger's time stamps rounded to a decimal resolution (12.8 kHz to 1 µs: the interval then varies by
    1.1 %) are read as the uniform grid they round; a missing sample is still an error. A Latin-1 comment
    (device exports) is read as such."""
    fs, n = 12_800.0, 800
    t = np.arange(n) / fs
    x = np.sin(t * 300.0)
    rows = "".join(f"{ti:.6f},{float(xi)!r}\n" for ti, xi in zip(t, x))
    path = tmp_path / "rounded.csv"
    path.write_bytes(("# Ort = München\ntime_s,plate_acceleration_m_s2\n" + rows).encode("latin-1"))
    rec = lf.read_record(path)
    k = np.arange(n)
    assert np.max(np.abs(np.diff(rec.time) - rec.dt)) < 1e-15  # uniform, within the rounding of the truth:
    np.testing.assert_allclose(rec.time, t, rtol=0, atol=0.5e-6)
    assert rec.fs == pytest.approx(fs, rel=1e-4) and rec.time[0] + k[-1] * rec.dt == pytest.approx(rec.time[-1])
    np.testing.assert_array_equal(rec.channels["plate_acceleration_m_s2"], x)
    assert "München" in str(rec.metadata) or "Ort" in str(rec.metadata)
    gap = "".join(f"{ti:.6f},{float(xi)!r}\n" for k, (ti, xi) in enumerate(zip(t, x)) if k != 400)
    (tmp_path / "gap.csv").write_text("time_s,plate_acceleration_m_s2\n" + gap)
    with pytest.raises(lf.RecordError, match="uniformly sampled"):
        lf.read_record(tmp_path / "gap.csv")


def test_outputs_must_not_overwrite_a_record_or_each_other(records, tmp_path, capsys):
    victim = tmp_path / "victim.csv"
    victim.write_bytes((records / "site0.csv").read_bytes())
    before = victim.read_bytes()
    cases = [
        (["fit", str(victim), str(records / "site1.csv"), "--summary", str(victim)], "--summary"),
        (["fit", str(records / "site0.csv"), str(records / "site1.csv"), "--json", str(tmp_path / "o" / "site0.json"),
          "--out-dir", str(tmp_path / "o")], "--out-dir"),
        (["fit", str(records / "site0.csv"), str(records / "site1.csv"), "--summary", str(tmp_path / "o" / "summary.csv"),
          "--out-dir", str(tmp_path / "o")], "--out-dir"),
    ]
    for argv, option in cases:
        rc, out, err = _run(argv + ["--scenario", str(SCENARIO), "-q"], capsys)
        assert rc == 2 and err.startswith(f"lfwd: error: {option}:") and len(err.strip().splitlines()) == 1, err
    assert victim.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["victim.csv"]


def test_the_onset_is_found_in_a_long_noisy_pre_trigger():
    """3 % noise (of the peak) in a 0.3 s pre-trigger, and in a 21 ms one, at 1.2, 4 and 12.8 kHz: the first
    sample beyond the threshold lies at the impact (within 2 ms after it), not in the noise. With the noise
    sd taken from the first 2 ms alone, 1-4 of 12 such records per case started the fit in the noise."""
    from lfwd_jax.inverse import _onset

    soil = lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=1.2e8)
    res = lf.simulate(soil, options=lf.Options(duration=0.05, dt=1e-5))
    t_sim, a_sim = res.time, res.series["ap"][0]
    rng = np.random.default_rng(7)
    for fs in (1_200.0, 4_000.0, 12_800.0):
        for pre in (0.0213, 0.3013):
            for _ in range(12):
                t = np.arange(int((pre + 0.05) * fs)) / fs
                a = np.interp(t - pre, t_sim, a_sim, left=0.0)
                a = a + 0.05 * np.abs(a_sim).max() + 0.03 * np.abs(a_sim).max() * rng.standard_normal(t.size)
                _, k1, _ = _onset(a, fs)
                assert pre - 1e-9 < t[k1] < pre + 0.002, (fs, pre, t[k1])


def test_a_start_from_the_record_is_made_resolvable_and_a_given_one_names_dt_max(tmp_path):
    """Starting moduli estimated from the record are only where the starts are centred: one too stiff for
    the fit's step (a baseline inside the pulse) is softened until the step resolves it. Starting values the
    user gives that need a finer step than a given dt_max get an error naming it (fit.dt_max, the fit's own
    setting); without dt_max the fit takes the step that resolves them."""
    from lfwd_jax.inverse import _resolvable_start
    from lfwd_jax.solver import resolution_check
    from lfwd_jax.system import assemble

    device, opts = lf.Device(), lf.Options(dt=1e-4, duration=0.04)
    stiff = lf.SawToothNearField(E_dyn_l=3e9, E_dyn_u=6e9, K_p=6e9)
    assert resolution_check(assemble(device, stiff.coefficients(device.plate_radius)), opts)[1] is not None
    soft = _resolvable_start(stiff, device, opts)
    assert resolution_check(assemble(device, soft.coefficients(device.plate_radius)), opts)[1] is None
    assert soft.E_dyn_l < stiff.E_dyn_l and soft.E_dyn_u / soft.E_dyn_l == pytest.approx(2.0)
    rec = reference_record(TRUTH, fs=5_000, seed=3)
    with pytest.raises(lf.ParameterError) as exc:
        lf.fit(rec, soil=stiff, dt_max=1e-4)
    assert exc.value.field == "dt_max" and "E_dyn_l = 3e+09" in str(exc.value), str(exc.value)  # the keyword
    p = lf.inverse.prepare(rec, soil=stiff)  # set up only: the fit itself is test_fit_modes.py's
    assert p.step_reason == "stiff soil" and p.spec.step < 1e-4
    lf.check_inputs(device, stiff, p.spec.options())


def test_an_unknown_model_names_the_option(records, capsys):
    rc, out, err = _run(["fit", str(records / "site0.csv"), "--model", "sawtooth+nearfeld"], capsys)
    assert rc == 2 and err.startswith("lfwd: error: --model: must be one of") and "sawtooth+nearfield" in err, err
