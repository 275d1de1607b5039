"""Exported programs kept on disk (lfwd_jax/_programs.py): read back, they give the numbers of the direct call
bit for bit (a Monte Carlo chunk with the sparse event path, a fit, a simulation, elasticities); a file is
found again only for the same trace (static key, argument shapes and dtypes, the package's constants); an
unreadable file is exported again.

Each test gets its own empty program folder (the run's shared one, tests/conftest.py, is set aside), and
``jax.export.export`` is made to fail where a program must come from its file.
"""
from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lfwd_jax as lf
from lfwd_jax import _programs, solver
from records_ref import reference_record

montecarlo = sys.modules["lfwd_jax.montecarlo"]


@pytest.fixture
def programs(tmp_path, monkeypatch):
    monkeypatch.setattr(_programs, "_DIR", None)
    monkeypatch.setattr(_programs, "_LOADED", {})
    _programs.enable(tmp_path)
    return tmp_path / _programs.SUBDIR


def _from_file_only(monkeypatch):
    """Forget the programs loaded in this process and forbid exporting: the next ones must come from their
    files. Returns the list of export attempts (a failed export falls back to the direct call silently)."""
    attempts = []

    def no_export(*a, **k):
        attempts.append(a)
        raise RuntimeError("exported again instead of read back")

    _programs._LOADED.clear()
    monkeypatch.setattr(jax.export, "export", no_export)
    return attempts


def test_nothing_is_kept_without_a_folder(monkeypatch):
    monkeypatch.setattr(_programs, "_DIR", None)
    assert _programs.cached("t", jax.jit(lambda x: x), "k", (jnp.ones(2),)) is None
    _programs.enable("")
    assert _programs._DIR is None


def test_a_program_with_pytree_arguments_is_read_back(programs, monkeypatch):
    def f(tree, c):
        return {"y": tree["a"] * 2.0 + tree["b"] - c}

    args = ({"a": jnp.arange(3.0), "b": jnp.ones(3)}, jnp.asarray(0.5))
    first = _programs.cached("t", f, "k", args)(*args)
    files = list(programs.glob("t-*.jaxexport"))
    assert len(files) == 1
    attempts = _from_file_only(monkeypatch)
    again = _programs.cached("t", f, "k", args)(*args)
    assert not attempts
    np.testing.assert_array_equal(first["y"], [0.5, 2.5, 4.5])
    np.testing.assert_array_equal(again["y"], first["y"])


def test_an_unreadable_file_is_exported_again(programs):
    args = (jnp.arange(4.0),)
    _programs.cached("t", jax.jit(lambda x: 3.0 * x), "k", args)
    (path,) = programs.glob("t-*.jaxexport")
    path.write_bytes(b"not a program")
    _programs._LOADED.clear()
    out = _programs.cached("t", jax.jit(lambda x: 3.0 * x), "k", args)(*args)
    np.testing.assert_array_equal(out, [0.0, 3.0, 6.0, 9.0])
    assert jax.export.deserialize(bytearray(path.read_bytes())) is not None  # rewritten whole


def test_the_file_follows_what_shapes_the_trace(programs, monkeypatch):
    f = jax.jit(lambda x: x + 1.0)

    def names():
        return {p.name for p in programs.glob("t-*.jaxexport")}

    _programs.cached("t", f, "k", (jnp.zeros(3),))
    one = names()
    _programs._LOADED.clear()
    _programs.cached("t", f, "k", (jnp.ones(3),))  # other values, the same trace: the same file
    assert names() == one
    _programs.cached("t", f, "other", (jnp.zeros(3),))  # another static key
    _programs.cached("t", f, "k", (jnp.zeros(4),))  # another shape
    _programs.cached("t", f, "k", (jnp.zeros(3, jnp.float32),))  # another dtype
    assert len(names()) == 4
    monkeypatch.setattr(solver, "EVENT_GROUP", solver.EVENT_GROUP * 2)  # a constant changed at run time
    _programs.cached("t", f, "k", (jnp.zeros(3),))
    assert len(names()) == 5


def test_a_kept_monte_carlo_chunk_gives_the_same_table(programs, monkeypatch):
    scen = lf.from_dict({"soil": {"model": "sawtooth+nearfield", "E_dyn_l": 8e7, "E_dyn_u": 1.6e8, "K_p": 8e7}})
    vary = {"soil": {"E_dyn_l": {"dist": "lognormal", "median": 8e7, "cov": 0.3},
                     "K_p": {"dist": "uniform", "low": 4e7, "high": 2e8}}}
    st = montecarlo.study(scen, samples=70, vary=vary, seed=3)
    x = montecarlo._put(np.arange(montecarlo._width(st), dtype=np.int64), montecarlo._quick(st.samples))
    draw, simulate = montecarlo._chunk_programs(st)  # the chunk's two programs, compiled directly
    options = montecarlo._compiler_options(montecarlo._quick(st.samples))
    theta, tables = draw.lower(x).compile(options)(x)
    direct = simulate.lower(theta, tables).compile(options)(theta, tables)
    monkeypatch.setattr(montecarlo, "_PROGRAMS", dict(montecarlo._PROGRAMS))
    for key in [k for k in montecarlo._PROGRAMS if k[0] == "compiled"]:
        del montecarlo._PROGRAMS[key]
    montecarlo.compiled_chunk(st)  # exported, kept
    assert len(list(programs.glob("montecarlo-*.jaxexport"))) == 1
    assert len(list(programs.glob("montecarlo_draw-*.jaxexport"))) == 1
    for key in [k for k in montecarlo._PROGRAMS if k[0] == "compiled"]:
        del montecarlo._PROGRAMS[key]
    attempts = _from_file_only(monkeypatch)
    theta_k, kept = montecarlo.compiled_chunk(st)(x)
    assert not attempts and len(_programs._LOADED) == 2
    np.testing.assert_array_equal(np.asarray(theta_k), np.asarray(theta))
    np.testing.assert_array_equal(np.asarray(kept), np.asarray(direct))
    assert np.isfinite(np.asarray(direct)[:, :4]).all()


@pytest.mark.slow  # the mechanism is the one of the chunk and the simulation above and below; a fit is 50 s
def test_a_kept_fit_gives_the_same_result(programs, monkeypatch):
    truth = lf.Cone(E_dyn=6e7)
    rec = reference_record(truth, fs=5000.0, impact_time=3.3e-3, seed=4)
    kw = dict(soil=lf.Cone(E_dyn=9e7), parameters=["E_dyn"], starts=4, refine=1)
    monkeypatch.setattr(_programs, "_DIR", None)
    direct = lf.fit(rec, **kw)
    _programs.enable(programs.parent)
    exported = lf.fit(rec, **kw)
    assert len(list(programs.glob("fit-*.jaxexport"))) == 1
    attempts = _from_file_only(monkeypatch)
    kept = lf.fit(rec, **kw)
    assert not attempts and len(_programs._LOADED) == 1
    for res in (exported, kept):
        assert res.parameters == direct.parameters
        assert res.std == direct.std
        assert res.impact_time_s == direct.impact_time_s
    assert abs(direct.parameters["E_dyn"] / 6e7 - 1) < 0.02


def test_a_kept_simulation_gives_the_same_series(programs, monkeypatch):
    soil = lf.SawToothNearField(E_dyn_l=7e7, E_dyn_u=1.5e8, K_p=9e7)
    kw = dict(dt=5e-5, duration=0.04, drops=2)
    monkeypatch.setattr(_programs, "_DIR", None)
    direct = lf.simulate(soil, **kw)
    _programs.enable(programs.parent)
    lf.simulate(soil, **kw)
    assert len(list(programs.glob("simulate-*.jaxexport"))) == 1
    attempts = _from_file_only(monkeypatch)
    kept = lf.simulate(soil, **kw)
    assert not attempts and len(_programs._LOADED) == 1
    for k in direct.series:
        np.testing.assert_array_equal(kept.series[k], direct.series[k])
    for k in direct.evaluation:
        np.testing.assert_array_equal(kept.evaluation[k], direct.evaluation[k])


@pytest.mark.slow  # as the kept fit: two more programs of the same mechanism, 30-35 s
def test_kept_elasticities_are_the_same(programs, monkeypatch):
    scen = lf.from_dict({"soil": {"model": "cone", "E_dyn": 8e7}})
    st = montecarlo.study(scen, samples=5, vary={"soil": {"E_dyn": {"dist": "lognormal", "median": 8e7, "cov": 0.3}}},
                          duration=0.03)
    monkeypatch.setattr(_programs, "_DIR", None)
    monkeypatch.setattr(montecarlo, "_PROGRAMS", dict(montecarlo._PROGRAMS))

    def forget_compiled():  # the programs compiled in this process (montecarlo._compiling)
        for key in [k for k in montecarlo._PROGRAMS if k[0].startswith("compiled")]:
            del montecarlo._PROGRAMS[key]

    forget_compiled()
    direct = montecarlo.elasticities(st)["E_dyn"]
    _programs.enable(programs.parent)
    forget_compiled()
    montecarlo.elasticities(st)
    assert len(list(programs.glob("elasticities-*.jaxexport"))) == 1
    assert len(list(programs.glob("peak_step-*.jaxexport"))) == 1  # the s_max steps that end its records
    attempts = _from_file_only(monkeypatch)
    forget_compiled()
    kept = montecarlo.elasticities(st)["E_dyn"]
    assert not attempts and len(_programs._LOADED) == 2
    np.testing.assert_array_equal(kept, direct)
    assert np.all((direct > 0.5) & (direct < 1.5))  # Evd about proportional to E_dyn for a cone
