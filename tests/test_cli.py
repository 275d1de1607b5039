"""The command line contract: ``lfwd simulate SCENARIO.toml -o OUT.csv [--json S.json] [--plot F.png]``.

Every run is a real subprocess (``python -m lfwd_jax.cli``, and once the ``lfwd`` entry point), started by
one module fixture (in parallel where there are cores to spare); each test then checks one run's outcome.
A good run costs one JAX import and compile (~6 s on 2 cores), a bad one exits before compiling (~1.2 s),
so the good path is batched into two runs and the CLI checks one case of each kind of bad input; the
whole table of bad scenarios is checked in-process through the Python API in test_scenario.py.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import stat
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from scenario_cases import BAD, GOOD

MODULE = [sys.executable, "-m", "lfwd_jax.cli"]
GOOD_DURATION, GOOD_DROPS, DT = 0.03, 2, 1e-5

CONTRACT_COLUMNS = (
    "time_s", "plate_displacement_m", "plate_velocity_m_s", "plate_acceleration_m_s2", "weight_displacement_m",
    "buffer_force_N", "soil_force_N", "in_contact",
)
SUMMARY_KEYS = ("s_max_mm", "Evd_MN_m2", "s_over_v_ms", "buffer_force_max_N", "contact_duration_s")

#: One bad scenario of each kind (the names are keys of scenario_cases.BAD).
CLI_BAD_SCENARIOS = (
    "typo_device_key", "typo_section", "key_of_other_model", "missing_E_dyn_l", "drop_mass_zero", "poisson_half",
    "E_dyn_negative", "dt_too_coarse", "malformed_toml",
)

CONE_ONE_DROP = '[soil]\nmodel = "cone"\nE_dyn = 8e7\n[simulation]\nduration = 0.03\ndt = 2e-5\n'


def _entry_point():
    exe = Path(sys.executable).with_name("lfwd")
    return str(exe) if exe.exists() else shutil.which("lfwd")


def _outputs(d: Path):
    """The output arguments every run gets, in a directory that does not exist yet."""
    return ["-o", str(d / "out" / "new" / "run.csv"), "--json", str(d / "out" / "run.json"),
            "--plot", str(d / "out" / "run.png")]


def _jobs(root: Path) -> dict:
    """name -> (argv, directory): each run in its own directory, holding only its scenario file."""
    jobs = {}

    def add(name, text, argv=None, exe=MODULE):
        d = root / name
        d.mkdir()
        if text is not None:
            (d / "scenario.toml").write_text(text)
        jobs[name] = (exe + (argv or ["simulate", str(d / "scenario.toml")] + _outputs(d)), d)

    add("good", GOOD)
    ep = _entry_point()
    if ep:
        add("good_entry_point", CONE_ONE_DROP, ["simulate", "scenario.toml", "-o", "one.csv", "-q"], exe=[ep])
    for name in CLI_BAD_SCENARIOS:
        add(name, BAD[name][0])
    add("missing_file", None)
    add("bad_csv_suffix", CONE_ONE_DROP, ["simulate", "scenario.toml", "-o", "run.txt"])
    (root / "output_below_file").mkdir()
    (root / "output_below_file" / "afile").write_text("")
    jobs["output_below_file"] = (
        MODULE + ["simulate", str(root / "good" / "scenario.toml"), "-o", str(root / "output_below_file" / "afile" / "x" / "run.csv")],
        root / "output_below_file",
    )
    add("no_output_option", CONE_ONE_DROP, ["simulate", "scenario.toml"])
    return jobs


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    jobs = _jobs(root)

    def one(item):
        name, (argv, d) = item
        before = sorted(p.name for p in d.iterdir())
        t0 = time.perf_counter()
        proc = subprocess.run(argv, cwd=d, capture_output=True, text=True, timeout=300)
        return name, dict(proc=proc, dir=d, before=before, seconds=time.perf_counter() - t0)

    # the good runs come first in ``jobs``: they are the slow ones
    # JAX processes use several threads each: run them side by side only where there are cores to spare
    with ThreadPoolExecutor(max_workers=max(1, (os.cpu_count() or 1) // 4)) as pool:
        out = dict(pool.map(one, jobs.items()))
    timings = ", ".join(f"{n} {r['seconds']:.1f}s" for n, r in out.items())
    print(f"\nCLI run times: {timings}")
    return out


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


# ---------------------------------------------------------------------------------------------- good runs


def test_good_run_succeeds(runs):
    r = runs["good"]
    assert r["proc"].returncode == 0, r["proc"].stderr
    assert "Traceback" not in r["proc"].stderr
    assert "s_max [mm]" in r["proc"].stdout  # the summary table


def test_good_run_creates_missing_output_directories(runs):
    out = runs["good"]["dir"] / "out"
    assert (out / "new" / "run.csv").is_file()
    assert (out / "run.json").is_file()
    assert (out / "run.png").is_file()


def test_good_run_csv(runs):
    header, rows = _read_csv(runs["good"]["dir"] / "out" / "new" / "run.csv")
    assert header[0] == "drop"
    for col in CONTRACT_COLUMNS:
        assert col in header
    n = round(GOOD_DURATION / DT) + 1
    assert len(rows) == GOOD_DROPS * n
    assert all(len(row) == len(header) for row in rows)
    drop = [int(row[0]) for row in rows]
    assert drop == [1] * n + [2] * n
    t = [float(row[header.index("time_s")]) for row in rows]
    assert t[0] == 0.0 and t[n] == 0.0 and t[n - 1] == pytest.approx(GOOD_DURATION)
    assert {row[header.index("in_contact")] for row in rows} <= {"0", "1"}


def test_good_run_json(runs):
    d = runs["good"]["dir"]
    summary = json.loads((d / "out" / "run.json").read_text())
    for key in SUMMARY_KEYS:
        assert isinstance(summary[key], float)
    assert len(summary["drops"]) == GOOD_DROPS
    for drop in summary["drops"]:
        assert set(SUMMARY_KEYS) <= set(drop)
        # Evd = 1.5 r sigma / s_max = 22.5 / s_max[mm] MN/m^2 for r = 0.15 m
        assert drop["Evd_MN_m2"] == pytest.approx(22.5 / drop["s_max_mm"], rel=1e-12)
        assert 0 < drop["s_max_mm"] < 5 and 0 < drop["contact_duration_s"] < GOOD_DURATION
    assert summary["s_max_mm"] == summary["drops"][0]["s_max_mm"]
    # the CSV's plate displacement peaks at the reported s_max (within the grid)
    header, rows = _read_csv(d / "out" / "new" / "run.csv")
    zp = [float(row[header.index("plate_displacement_m")]) for row in rows if row[0] == "1"]
    assert max(zp) * 1e3 == pytest.approx(summary["s_max_mm"], rel=1e-3)


def test_good_run_png(runs):
    png = runs["good"]["dir"] / "out" / "run.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_good_run_leaves_no_temp_files_and_normal_permissions(runs):
    d = runs["good"]["dir"]
    names = sorted(str(p.relative_to(d)) for p in d.rglob("*"))
    assert names == ["out", "out/new", "out/new/run.csv", "out/run.json", "out/run.png", "scenario.toml"]
    umask = os.umask(0)
    os.umask(umask)
    for f in ("out/new/run.csv", "out/run.json", "out/run.png"):
        assert stat.S_IMODE((d / f).stat().st_mode) == 0o666 & ~umask, f


def test_entry_point_one_drop(runs):
    if "good_entry_point" not in runs:
        pytest.skip("the lfwd entry point is not installed next to this Python")
    r = runs["good_entry_point"]
    assert r["proc"].returncode == 0, r["proc"].stderr
    assert r["proc"].stdout == ""  # -q
    header, rows = _read_csv(r["dir"] / "one.csv")
    assert "drop" not in header and header[0] == "time_s"
    assert len(rows) == round(0.03 / 2e-5) + 1
    assert sorted(p.name for p in r["dir"].iterdir()) == ["one.csv", "scenario.toml"]


# ---------------------------------------------------------------------------------------------- bad input

BAD_CLI = {
    **{name: BAD[name][1:] for name in CLI_BAD_SCENARIOS},
    "missing_file": ("scenario", "file not found"),
    "bad_csv_suffix": ("-o/--output", ".csv"),
    "output_below_file": ("-o/--output", "not a directory"),
    "no_output_option": ("-o/--output", "required"),
}


@pytest.mark.parametrize("name", list(BAD_CLI))
def test_bad_input(runs, name):
    field, fragment = BAD_CLI[name]
    r = runs[name]
    proc = r["proc"]
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("lfwd: error: ")
    assert field in lines[0] and fragment in lines[0], lines[0]
    assert proc.stdout == ""
    # no output file, no created output directory, no stray temporary file
    assert sorted(p.name for p in r["dir"].iterdir()) == r["before"]


def test_staged_outputs_are_removed_on_failure(tmp_path):
    """commit_outputs: a writer that fails leaves neither files, temporaries nor created directories."""
    from lfwd_jax._io import commit_outputs

    def boom(p):
        p.write_text("partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        commit_outputs([(tmp_path / "a.csv", lambda p: p.write_text("ok")), (tmp_path / "x" / "y" / "b.json", boom)])
    assert list(tmp_path.iterdir()) == []


def test_enable_compilation_cache_sets_jax_cache_folder(tmp_path):
    """lf.enable_compilation_cache (what the lfwd command calls): the folder from the argument, from
    $LFWD_CACHE_DIR, switched off by an empty value; the folder is created."""
    code = (
        "import jax, lfwd_jax as lf\n"
        f"print(lf.enable_compilation_cache({str(tmp_path / 'a')!r}), jax.config.jax_compilation_cache_dir)\n"
        "print(lf.enable_compilation_cache(''))\n"
        "print(lf.enable_compilation_cache())\n"
    )
    env = dict(os.environ, LFWD_CACHE_DIR=str(tmp_path / "b"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].split() == [str(tmp_path / "a")] * 2
    assert lines[1] == "None"
    assert lines[2] == str(tmp_path / "b")
    assert (tmp_path / "a").is_dir() and (tmp_path / "b").is_dir()
    env["LFWD_CACHE_DIR"] = ""
    out = subprocess.run([sys.executable, "-c", "import lfwd_jax as lf; print(lf.enable_compilation_cache())"],
                         capture_output=True, text=True, env=env, timeout=120)
    assert out.stdout.strip() == "None", out.stderr


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, where no file can be created")
@pytest.mark.parametrize("option", ["-o", "--json", "--plot"])
def test_an_output_where_no_file_can_be_made_is_named_before_anything_runs(option, tmp_path, capsys):
    """An output in a folder where files cannot be created (here /proc; elsewhere a read-only file system)
    failed only after the simulation, naming no option. The outputs are probed first: one line naming the
    option and the folder, exit 2, nothing written."""
    from lfwd_jax.cli import main

    scen = tmp_path / "s.toml"
    scen.write_text(CONE_ONE_DROP)
    names = {"-o": "run.csv", "--json": "run.json", "--plot": "run.png"}
    argv = ["simulate", str(scen), "-o", str(tmp_path / "run.csv")]
    bad = f"/proc/lfwd-no-such-folder/{names[option]}"
    argv = argv + [option, bad] if option != "-o" else ["simulate", str(scen), "-o", bad]
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"lfwd: error: {'-o/--output' if option == '-o' else option}: cannot write a file in /proc"), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]
