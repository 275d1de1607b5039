"""Monte Carlo (lfwd_jax/montecarlo.py and ``lfwd montecarlo``).

Checked against independent things: the distributions' closed-form moments (statistically, with
tolerances of several standard errors), the copula's target correlation, the full simulation ``lf.run``
and the event-located reference solver (tests/reference.py) for the reduced path, central finite
differences for the elasticities; chunking, resuming and sharding against an uninterrupted single-device
run (byte for byte / exactly). All studies share one study definition, so that the chunk program is
compiled once per width.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lfwd_jax as lf
from conftest import reference
from lfwd_jax.montecarlo import (
    OUTPUT_KEYS, _models, _parameter_program, check_samples, elasticities, run_chunks, study,
)

ROOT = Path(__file__).resolve().parents[1]
MODULE = [sys.executable, "-m", "lfwd_jax.cli"]

BASE = {"soil": {"model": "sawtooth+nearfield", "E_dyn_l": 8e7, "E_dyn_u": 1.6e8, "K_p": 8e7}}
VARY = {
    "soil": {"E_dyn_l": {"dist": "lognormal", "median": 8e7, "cov": 0.25},
             "K_p": {"dist": "uniform", "low": 4e7, "high": 2e8}},
    "device": {"drop_height": {"dist": "truncnormal", "mean": 0.72, "std": 0.02, "low": 0.69, "high": 0.74}},
}
CORR = {"names": ["soil.E_dyn_l", "soil.K_p"], "matrix": [[1.0, 0.6], [0.6, 1.0]]}


def scenario(mc=None):
    data = dict(BASE)
    if mc is not None:
        data["montecarlo"] = mc
    return lf.from_dict(data)


@pytest.fixture(scope="module")
def st():
    return study(scenario({"vary": VARY, "correlation": CORR, "samples": 37, "seed": 5, "chunk_size": 16}))


@pytest.fixture(scope="module")
def table(st):
    rows, _ = run_chunks(st)
    return rows


# ---------------------------------------------------------------------------------------------- sampling


def _draw(vary, n=40000, correlation=None, seed=11):
    s = study(scenario({"vary": vary, "samples": n, "seed": seed, "chunk_size": n, "correlation": correlation}))
    return np.asarray(_parameter_program(s)(jnp.arange(n, dtype=jnp.int64)))


def test_distribution_moments_and_ranges():
    vary = {"soil": {
        "E_dyn_l": {"dist": "normal", "mean": 8e7, "std": 1e7},
        "E_dyn_u": {"dist": "lognormal", "median": 1.6e8, "cov": 0.3},
        "K_p": {"dist": "uniform", "low": 4e7, "high": 2e8},
        "density": {"dist": "truncnormal", "mean": 2000.0, "std": 200.0, "low": 1900.0, "high": 2500.0},
    }}
    x = _draw(vary)
    n = len(x)
    se = 1 / math.sqrt(n)
    # normal: mean, std
    assert abs(x[:, 0].mean() - 8e7) < 5 * 1e7 * se
    assert abs(x[:, 0].std() / 1e7 - 1) < 5 * se
    # lognormal: median exp(mu), coefficient of variation sqrt(exp(sigma^2) - 1)
    assert abs(np.median(x[:, 1]) / 1.6e8 - 1) < 6 * 0.3 * se
    assert abs(x[:, 1].std() / x[:, 1].mean() - 0.3) < 0.02
    # uniform: range, mean, variance (b - a)^2 / 12
    assert x[:, 2].min() >= 4e7 and x[:, 2].max() <= 2e8
    assert abs(x[:, 2].mean() - 1.2e8) < 5 * (1.6e8 / math.sqrt(12)) * se
    assert abs(x[:, 2].var() / (1.6e8**2 / 12) - 1) < 0.03
    # truncated normal: range and the closed-form mean mu + sigma (phi(a) - phi(b)) / (Phi(b) - Phi(a))
    a, b = (1900 - 2000) / 200, (2500 - 2000) / 200
    phi = lambda t: math.exp(-t * t / 2) / math.sqrt(2 * math.pi)  # noqa: E731
    Phi = lambda t: 0.5 * math.erfc(-t / math.sqrt(2))  # noqa: E731
    mean = 2000 + 200 * (phi(a) - phi(b)) / (Phi(b) - Phi(a))
    assert x[:, 3].min() >= 1900 and x[:, 3].max() <= 2500
    assert abs(x[:, 3].mean() - mean) < 5 * 200 * se


def test_copula_acts_on_the_normals_before_the_marginals():
    """Lognormal marginals: the Gaussian copula correlates ln x with the given coefficient (the normals
    are correlated, then mapped); the variables themselves less, by the closed form
    (exp(rho s1 s2) - 1) / sqrt((exp(s1^2) - 1)(exp(s2^2) - 1)) of correlated lognormals."""
    vary = {"soil": {"E_dyn_l": {"dist": "lognormal", "median": 8e7, "cov": 0.6},
                     "E_dyn_u": {"dist": "lognormal", "median": 1.6e8, "cov": 0.9}}}
    corr = {"names": ["soil.E_dyn_l", "soil.E_dyn_u"], "matrix": [[1.0, 0.8], [0.8, 1.0]]}
    x = _draw(vary, correlation=corr)
    assert abs(np.corrcoef(np.log(x.T))[0, 1] - 0.8) < 0.01
    s1, s2 = math.sqrt(math.log1p(0.36)), math.sqrt(math.log1p(0.81))
    want = math.expm1(0.8 * s1 * s2) / math.sqrt(math.expm1(s1**2) * math.expm1(s2**2))
    assert want < 0.79 and abs(np.corrcoef(x.T)[0, 1] - want) < 0.03


# the other ways of giving a distribution: each against scipy.stats' own distribution of the same
# parameters (Kolmogorov-Smirnov statistic below its 1 % critical value, 1.63 / sqrt(n)), through the study's
# draw program
OTHER_PARAMETRIZATIONS = {
    "lognormal_mean_std": ({"dist": "lognormal", "mean": 1e8, "std": 3e7},
                           lambda st: st.lognorm(s=math.sqrt(math.log(1.09)), scale=1e8 / math.sqrt(1.09))),
    "lognormal_mean_cov": ({"dist": "lognormal", "mean": 1e8, "cov": 0.5},
                           lambda st: st.lognorm(s=math.sqrt(math.log(1.25)), scale=1e8 / math.sqrt(1.25))),
    "lognorm_mu_sigma": ({"dist": "lognorm", "mu": math.log(9e7), "sigma": 0.4},
                         lambda st: st.lognorm(s=0.4, scale=9e7)),
    "gaussian_mean_cov": ({"dist": "gaussian", "mean": 9e7, "cov": 0.1}, lambda st: st.norm(9e7, 9e6)),
    "normal_mu_sigma": ({"dist": "normal", "mu": 9e7, "sigma": 9e6}, lambda st: st.norm(9e7, 9e6)),
    "uniform_min_max": ({"dist": "uniform", "min": 4e7, "max": 2e8}, lambda st: st.uniform(4e7, 1.6e8)),
    "truncnormal_mu_sd_min": ({"dist": "truncnormal", "mu": 8e7, "sd": 4e7, "min": 1e7},
                              lambda st: st.truncnorm(-1.75, np.inf, loc=8e7, scale=4e7)),
    "truncnorm_low_only": ({"dist": "truncnorm", "mean": 8e7, "std": 4e7, "low": 1e7},
                           lambda st: st.truncnorm(-1.75, np.inf, loc=8e7, scale=4e7)),
    "truncated_normal_high_only": ({"dist": "truncated_normal", "mean": 8e7, "cov": 0.25, "high": 9e7},
                                   lambda st: st.truncnorm(-np.inf, 0.5, loc=8e7, scale=2e7)),
    # an interval far above the mean: Phi(a) is 1 - 1e-15 there, the mirrored interval keeps the tail
    "truncnormal_far_tail": ({"dist": "truncnormal", "mean": 1e7, "std": 1e7, "low": 9e7, "high": 1e8},
                             lambda st: st.truncnorm(8.0, 9.0, loc=1e7, scale=1e7)),
}


@pytest.mark.parametrize("name", list(OTHER_PARAMETRIZATIONS))
def test_other_parametrizations_draw_the_same_distribution_as_scipy(name):
    stats = pytest.importorskip("scipy.stats")
    spec, ref = OTHER_PARAMETRIZATIONS[name]
    x = _draw({"soil": {"K_p": spec}}, n=20000)[:, 0]
    dist = ref(stats)
    assert stats.kstest(x, dist.cdf).statistic < 1.63 / math.sqrt(len(x))
    lo, hi = dist.support()
    assert x.min() >= lo and x.max() <= hi
    assert abs(x.mean() / dist.mean() - 1) < 5 * dist.std() / dist.mean() / math.sqrt(len(x))


def test_correlation_names_may_be_the_csv_columns():
    """``E_dyn_l`` for ``soil.E_dyn_l`` where no other section varies that key: the same factor."""
    vary = {"soil": {"E_dyn_l": {"dist": "normal", "mean": 8e7, "std": 1e7},
                     "K_p": {"dist": "normal", "mean": 1e8, "std": 1e7}}}
    full = study(scenario({"vary": vary, "correlation": CORR}))
    short = study(scenario({"vary": vary, "correlation": {**CORR, "names": ["E_dyn_l", "K_p"]}}))
    assert full.cholesky is not None and np.array_equal(full.cholesky, short.cholesky)
    with pytest.raises(lf.ScenarioError, match="distinct"):
        study(scenario({"vary": vary, "correlation": {**CORR, "names": ["E_dyn_l", "soil.E_dyn_l"]}}))


def test_a_distribution_given_two_ways_is_one_study():
    """The canonical parameters are what the summary shows and what --resume compares."""
    a = study(scenario({"vary": {"soil": {"K_p": {"dist": "lognormal", "median": 8e7, "cov": 0.3}}}}))
    b = study(scenario({"vary": {"soil": {"K_p": {"dist": "lognormal", "mean": 8e7 * math.sqrt(1.09), "cov": 0.3}}}}))
    assert a.dists[0].kind == b.dists[0].kind == "lognormal"
    assert np.allclose(a.dists[0].params, b.dists[0].params, rtol=1e-15)


def test_copula_correlation():
    vary = {"soil": {"E_dyn_l": {"dist": "normal", "mean": 8e7, "std": 1e7},
                     "E_dyn_u": {"dist": "normal", "mean": 1.6e8, "std": 2e7},
                     "K_p": {"dist": "normal", "mean": 1e8, "std": 1e7}}}
    corr = {"names": ["soil.E_dyn_l", "soil.E_dyn_u"], "matrix": [[1.0, 0.7], [0.7, 1.0]]}
    x = _draw(vary, correlation=corr)
    r = np.corrcoef(x.T)
    assert abs(r[0, 1] - 0.7) < 0.02
    assert abs(r[0, 2]) < 0.03 and abs(r[1, 2]) < 0.03  # not listed: independent


# ---------------------------------------------------------------------------------------------- reduced path


def test_reduced_path_equals_full_run_and_reference(st, table):
    d = len(st.names)
    for i in (0, 3):
        device, soil = _models(st, [float(v) for v in table[i, :d]])
        device, soil = dataclasses.replace(device), dataclasses.replace(soil)
        _, ev = lf.run(device, soil, st.options)
        for j, k in enumerate(OUTPUT_KEYS):
            assert table[i, d + j] == pytest.approx(float(ev[k][0]), rel=1e-9, abs=1e-12), k
        ref = reference(soil, device, st.options, stride=10)
        got = dict(zip(OUTPUT_KEYS, table[i, d:]))
        assert abs(got["s_max_mm"] * 1e-3 / ref["s_max"] - 1) < 1e-6
        assert abs(got["buffer_force_max_N"] / ref["Fb_max"] - 1) < 1e-6
        assert abs(got["contact_duration_s"] / ref["t_first_uplift"] - 1) < 1e-6


def test_a_coarse_step_keeps_the_figures(st):
    """The propagators are exact between switches and the switches are located inside the step, so a coarse
    step loses little (benchmarks/montecarlo.py times dt = 5e-4 s too): samples of the study at dt = 5e-4 s,
    80 steps per 40 ms record, against the event-located reference solver. s_max (and so Evd) within 1e-5,
    the other figures the reference gives within 2e-4 (these samples: at most 1.2e-5 at 5e-4 s, and 9e-4,
    the permanent set, at 1e-3 s; 512 samples of the benchmark's study gave at most 2e-6 and 1.1e-4 against
    dt = 1e-5 s, docs/montecarlo.md)."""
    # past check_samples' limit for this box (1/20 of the shortest period), which also guards the grid peaks;
    # the chunk program itself runs any dt
    coarse = dataclasses.replace(st, options=st.options.replace(dt=5e-4))
    rows, _ = run_chunks(coarse)
    d = len(st.names)
    for i in range(4):
        device, soil = _models(coarse, [float(v) for v in rows[i, :d]])
        device, soil = dataclasses.replace(device), dataclasses.replace(soil)
        ref = reference(soil, device, coarse.options)
        got = dict(zip(OUTPUT_KEYS, rows[i, d:]))
        assert abs(got["s_max_mm"] * 1e-3 / ref["s_max"] - 1) < 1e-5
        pairs = {"s_over_v_ms": ref["s_max"] / ref["vp_max"] * 1e3, "plate_velocity_max_m_s": ref["vp_max"],
                 "buffer_force_max_N": ref["Fb_max"], "contact_duration_s": ref["t_first_uplift"],
                 "permanent_set_mm": ref["zpl_end"] * 1e3}
        for k, want in pairs.items():
            assert abs(got[k] / want - 1) < 2e-4, (i, k, got[k], want)


def test_chunk_size_does_not_change_results(st, table):
    other, _ = run_chunks(dataclasses.replace(st, chunk_size=7))
    np.testing.assert_array_equal(other, table)


def test_the_two_chunk_programs_equal_one_program(st, table):
    """A chunk runs as two programs, the draw with the propagators and then the simulation, so that XLA
    compiles them at once (montecarlo.compile_ahead). The table equals that of one program that computes
    each block's propagators inside its own simulation, as lf.run_reduced_many does by itself, to round-off
    (XLA compiles the propagators' loops in another context: 15 of the 481 numbers here differ, by at most
    5e-15 relative; the benchmark's study gave the same table bit for bit). A wrong wiring (another sample's
    or mode's propagators) would be off at 1e-3 or more."""
    montecarlo = sys.modules["lfwd_jax.montecarlo"]

    def one(i):
        theta = jax.vmap(lambda k: montecarlo._parameters(st, k))(i)
        f = montecarlo._figures_many(st, theta)
        return theta, jnp.stack([f[k] for k in OUTPUT_KEYS], axis=1)

    width, quick = montecarlo._width(st), montecarlo._quick(st.samples)
    rows = []
    for start in range(0, st.samples, width):
        x = montecarlo._put(np.arange(start, start + width, dtype=np.int64), quick)
        theta, out = montecarlo._batched(one, quick=quick).lower(x).compile(montecarlo._compiler_options(quick))(x)
        rows.append(np.concatenate([np.asarray(theta), np.asarray(out)], axis=1))
    np.testing.assert_allclose(np.concatenate(rows)[: st.samples], table, rtol=1e-13, atol=0)


def test_the_checks_of_a_small_study_use_the_chunks_draw(st, table, monkeypatch):
    """With the chunk programs compiling (compile_ahead), a small study's checks bound the values that the
    chunks simulate, from the chunks' draw program, and compile no parameter program of their own; a value out
    of range is still found."""
    montecarlo = sys.modules["lfwd_jax.montecarlo"]
    monkeypatch.setattr(montecarlo, "_PROGRAMS", {})
    montecarlo.compile_ahead(st)
    seen = []
    monkeypatch.setattr(montecarlo, "_validate_fields", lambda s, lo, hi: seen.append((lo, hi)))
    check_samples(st)
    d = len(st.names)
    np.testing.assert_array_equal(seen[0][0], table[:, :d].min(0))
    np.testing.assert_array_equal(seen[0][1], table[:, :d].max(0))
    assert not [k for k in montecarlo._PROGRAMS if k[0] == "params"]
    monkeypatch.undo()
    wide = study(scenario({"vary": {"soil": {"E_dyn_l": {"dist": "normal", "mean": 8e7, "std": 8e7}}}, "samples": 64}))
    montecarlo.compile_ahead(wide)
    with pytest.raises(lf.ScenarioError, match="montecarlo.vary.soil.E_dyn_l"):
        check_samples(wide)


def test_a_small_study_compiles_quick_and_agrees_to_round_off(st, table, monkeypatch):
    """Without a level in XLA_FLAGS (this suite gives one, tests/conftest.py, so it is set aside here) a study
    of at most QUICK_SAMPLES samples compiles at LLVM level 0 and a larger one at CPU_COMPILER_OPTIONS' level
    2: the two tables agree to round-off, and each is its own program."""
    montecarlo = sys.modules["lfwd_jax.montecarlo"]
    monkeypatch.setattr(montecarlo, "_cpu_compiler_options", lambda: dict(montecarlo.CPU_COMPILER_OPTIONS))
    monkeypatch.setattr(montecarlo, "_PROGRAMS", {})
    assert montecarlo._compiler_options(quick=True)["xla_backend_optimization_level"] == 0
    assert montecarlo._compiler_options()["xla_backend_optimization_level"] == 2
    quick, _ = run_chunks(st)
    monkeypatch.setattr(montecarlo, "QUICK_SAMPLES", st.samples - 1)  # the same study counted as a large one
    full, _ = run_chunks(st)
    assert sorted({k[3] for k in montecarlo._PROGRAMS if k[0] == "compiled"}) == [False, True]
    np.testing.assert_allclose(quick, full, rtol=1e-12, atol=0)
    np.testing.assert_allclose(quick, table, rtol=1e-12, atol=0)


def test_elasticities_against_finite_differences(st, table, tmp_path):
    """wrt="all": the varied fields and every other positive numeric field of the device and the soil."""
    from lfwd_jax.api import run_reduced
    from lfwd_jax.montecarlo import check_wrt

    e = elasticities(st, samples=2, wrt="all", chunk_size=2)
    d = len(st.names)
    names = check_wrt(st, "all")
    assert names[:d] == st.names and "device.buffer_stiffness" in names and "soil.E_dyn_u" in names
    assert "device.buffer_precompression" not in names  # 0 for this device: no logarithmic derivative
    assert len(e) == len(names)
    for i in range(2):
        theta = [float(v) for v in table[i, :d]] + [float(getattr(st.scenario.device if n.startswith("device.")
                                                                   else st.scenario.soil, n.split(".", 1)[1]))
                                                    for n in names[d:]]

        def log_evd(j, factor):
            x = list(theta)
            x[j] *= factor
            device, soil = _models(st, x, names)
            return math.log(float(run_reduced(device, soil, st.options)["Evd_MN_m2"][0]))

        h = 1e-4
        for j, n in enumerate(names):
            fd = (log_evd(j, math.exp(h)) - log_evd(j, math.exp(-h))) / (2 * h)
            col = n.split(".", 1)[1]
            assert e[col][i] == pytest.approx(fd, abs=2e-5), n
    # their tornado plot (what montecarlo_study.ipynb and the command line's --tornado draw): a bar per field
    import matplotlib.pyplot as plt

    from lfwd_jax.montecarlo import tornado_plot

    fig = tornado_plot(e, tmp_path / "tornado.png")
    assert (tmp_path / "tornado.png").stat().st_size > 10_000
    assert len(fig.axes[0].patches) == len(names)
    plt.close(fig)


def test_elasticities_equal_those_of_the_whole_record(st, monkeypatch):
    """The elasticity program ends the records of a block of pairs after the latest of their s_max steps
    (pairs sorted by it, tests/test_batch.py checks the steps): the same numbers as over the whole record,
    bit for bit, over two calls of shuffled pairs."""
    montecarlo = sys.modules["lfwd_jax.montecarlo"]
    ended = elasticities(st, samples=20, chunk_size=10)
    steps = np.concatenate([np.asarray(montecarlo._peak_step_program(st, True)(jnp.arange(k, k + 10)))
                            for k in (0, 10)])
    assert np.unique(steps).size > 3 and steps.max() < st.options.n_steps // 2

    def whole_record(st_, quick=False):
        return jax.jit(lambda i: jnp.full(i.shape, st_.options.n_steps, jnp.int32))

    monkeypatch.setattr(montecarlo, "_peak_step_program", whole_record)
    monkeypatch.setattr(montecarlo, "_PROGRAMS", {k: v for k, v in montecarlo._PROGRAMS.items()
                                                  if k[0] != "compiled peak step"})  # compiled again, from it
    whole = elasticities(st, samples=20, chunk_size=10)
    for k in whole:
        np.testing.assert_array_equal(ended[k], whole[k], err_msg=k)


# ---------------------------------------------------------------------------------------------- bad input


BAD = {
    "unknown_dist": ({"soil": {"E_dyn_l": {"dist": "beta", "a": 1}}}, None, "montecarlo.vary.soil.E_dyn_l.dist"),
    "missing_param": ({"soil": {"E_dyn_l": {"dist": "lognormal", "median": 8e7}}}, None, "montecarlo.vary.soil.E_dyn_l.cov"),
    "cov_negative": ({"soil": {"E_dyn_l": {"dist": "lognormal", "median": 8e7, "cov": -0.1}}}, None,
                     "montecarlo.vary.soil.E_dyn_l.cov"),
    "std_zero": ({"soil": {"E_dyn_l": {"dist": "normal", "mean": 8e7, "std": 0}}}, None, "montecarlo.vary.soil.E_dyn_l.std"),
    "high_below_low": ({"soil": {"K_p": {"dist": "uniform", "low": 2e8, "high": 4e7}}}, None, "montecarlo.vary.soil.K_p.high"),
    "unknown_param": ({"soil": {"K_p": {"dist": "uniform", "low": 1, "high": 2, "mode": 1}}}, None,
                      "montecarlo.vary.soil.K_p.mode"),
    "field_not_in_scenario": ({"soil": {"E_dyn": {"dist": "normal", "mean": 8e7, "std": 1e7}}}, None,
                              "montecarlo.vary.soil.E_dyn"),
    "unknown_section": ({"simulation": {"dt": {"dist": "normal", "mean": 1e-5, "std": 1e-6}}}, None, "montecarlo.vary.simulation"),
    "not_positive_definite": (
        {"soil": {"E_dyn_l": {"dist": "normal", "mean": 8e7, "std": 1e7}, "K_p": {"dist": "normal", "mean": 8e7, "std": 1e7},
                  "E_dyn_u": {"dist": "normal", "mean": 1.6e8, "std": 1e7}}},
        {"names": ["soil.E_dyn_l", "soil.K_p", "soil.E_dyn_u"], "matrix": [[1, 0.9, -0.9], [0.9, 1, 0.9], [-0.9, 0.9, 1]]},
        "montecarlo.correlation.matrix"),
    "two_parametrizations": ({"soil": {"K_p": {"dist": "lognormal", "median": 8e7, "mean": 9e7}}}, None,
                             "montecarlo.vary.soil.K_p.mean"),
    "truncnormal_without_bounds": ({"soil": {"K_p": {"dist": "truncnormal", "mean": 8e7, "std": 1e7}}}, None,
                                   "montecarlo.vary.soil.K_p.low"),
    "truncnormal_without_mass": ({"soil": {"K_p": {"dist": "truncnormal", "mean": 8e7, "std": 1e6, "low": 2e8}}}, None,
                                 "montecarlo.vary.soil.K_p.low"),
    "normal_cov_of_zero_mean": ({"device": {"buffer_precompression": {"dist": "normal", "mean": 0.0, "cov": 0.1}}}, None,
                                "montecarlo.vary.device.buffer_precompression.mean"),
    "lognormal_mu_too_large": ({"soil": {"K_p": {"dist": "lognormal", "mu": 1e3, "sigma": 0.1}}}, None,
                               "montecarlo.vary.soil.K_p.mu"),
    "same_parameter_twice": ({"soil": {"K_p": {"dist": "normal", "mean": 8e7, "std": 1e7, "sd": 1e7}}}, None,
                             "montecarlo.vary.soil.K_p.sd"),
    "max_below_min": ({"soil": {"K_p": {"dist": "uniform", "min": 2e8, "max": 4e7}}}, None, "montecarlo.vary.soil.K_p.max"),
    "dist_not_a_string": ({"soil": {"K_p": {"dist": ["normal"], "mean": 8e7, "std": 1e7}}}, None,
                          "montecarlo.vary.soil.K_p.dist"),
    "samples_out_of_model_range": ({"soil": {"E_dyn_l": {"dist": "normal", "mean": 1e7, "std": 1e7}}}, None,
                                   "montecarlo.vary.soil.E_dyn_l"),
    "lognormal_cov_overflows": ({"soil": {"K_p": {"dist": "lognormal", "median": 8e7, "cov": 1e160}}}, None,
                                "montecarlo.vary.soil.K_p.cov"),
    "lognormal_std_overflows": ({"soil": {"K_p": {"dist": "lognormal", "mean": 1e-10, "std": 1e150}}}, None,
                                "montecarlo.vary.soil.K_p.std"),
    "empty_section": ({"soil": {}}, None, "montecarlo.vary"),
    "matrix_of_strings": (VARY, {"names": ["soil.E_dyn_l", "soil.K_p"], "matrix": [["1", "0.5"], ["0.5", "1"]]},
                          "montecarlo.correlation.matrix"),
    "matrix_of_booleans": (VARY, {"names": ["soil.E_dyn_l", "soil.K_p"], "matrix": [[True, False], [False, True]]},
                           "montecarlo.correlation.matrix"),
    "matrix_ragged": (VARY, {"names": ["soil.E_dyn_l", "soil.K_p"], "matrix": [[1.0, 0.5], [0.5]]},
                      "montecarlo.correlation.matrix"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input_names_the_field(name):
    vary, corr, field = BAD[name]
    mc = {"vary": vary, "samples": 2000, "chunk_size": 2000}
    if corr is not None:
        mc["correlation"] = corr
    with pytest.raises(lf.ScenarioError) as exc:
        check_samples(study(scenario(mc)))
    assert exc.value.field == field, str(exc.value)
    assert "\n" not in str(exc.value)


def test_a_normal_outside_the_models_range_is_told_how_to_bound_it():
    st = study(scenario({"vary": BAD["samples_out_of_model_range"][0], "samples": 2000, "chunk_size": 2000}))
    with pytest.raises(lf.ScenarioError, match="truncnormal") as exc:
        check_samples(st)
    assert exc.value.field == "montecarlo.vary.soil.E_dyn_l"
    bounded = {"soil": {"E_dyn_l": {"dist": "truncnormal", "mean": 1e7, "std": 1e7, "low": 1e6}}}
    check_samples(study(scenario({"vary": bounded, "samples": 2000, "chunk_size": 2000})))  # passes


@pytest.mark.parametrize("samples", [0, -3, 2**32 + 1])
def test_samples_must_be_positive(samples):
    """... and at most 2^32: sample i draws from fold_in(key, i), which takes i modulo 2^32."""
    with pytest.raises(lf.ScenarioError, match="montecarlo.samples"):
        study(scenario({"vary": VARY}), samples=samples)
    k = jax.random.PRNGKey(1)
    assert jax.random.normal(jax.random.fold_in(k, jnp.int64(5))) == jax.random.normal(jax.random.fold_in(k, jnp.int64(5 + 2**32)))


def test_api_arguments_of_the_wrong_kind_name_themselves(st, table):
    res = lf.MonteCarloResult(st, {k: table[:, j] for j, k in enumerate(list(st.columns) + list(OUTPUT_KEYS))}, None, {})
    for kwargs, field in (({"chunk_size": 0}, "chunk_size"), ({"samples": 2.5}, "samples"), ({"samples": 0}, "samples"),
                          ({"wrt": 3}, "wrt")):
        with pytest.raises(lf.ParameterError) as exc:
            res.elasticities(**kwargs)
        assert exc.value.field == field, (kwargs, str(exc.value))
    with pytest.raises(lf.ParameterError, match="keep_series"):
        lf.montecarlo(st.scenario, samples=3, vary=VARY, keep_series=5)
    with pytest.raises(lf.ScenarioError, match="montecarlo.seed"):
        study(st.scenario, seed=2**63)
    # a bare key names the section that has it, as in the CSV and the correlation's names
    from lfwd_jax.montecarlo import check_wrt

    assert check_wrt(st, ["K_p", "drop_height", "device.plate_mass"]) == ("soil.K_p", "device.drop_height",
                                                                           "device.plate_mass")
    rigid = study(lf.from_dict({"soil": {"model": "rigid"}}), samples=4,
                  vary={"device": {"drop_height": {"dist": "uniform", "low": 0.5, "high": 0.7}}})
    with pytest.raises(lf.ParameterError, match="rigid soil"):
        elasticities(rigid)


def test_elasticity_summary_without_a_finite_value():
    from lfwd_jax.montecarlo import elasticity_summary, format_elasticities

    s = elasticity_summary({"K_p": np.full(4, np.nan), "E_dyn_l": np.array([1.0, np.nan, 3.0])})
    assert s["K_p"] == {"mean": None, "std": None, "p5": None, "p50": None, "p95": None, "n": 0}
    assert s["E_dyn_l"]["mean"] == 2.0 and s["E_dyn_l"]["n"] == 2
    assert "n/a" in format_elasticities(s)


def test_a_damaged_chunk_is_simulated_again_on_resume(st, table, tmp_path):
    """Chunks are written atomically, so only damage or another program changes one: a chunk that cannot be
    read, or has another shape, is simulated again, and the table is the uninterrupted one."""
    parts = tmp_path / "s.csv.parts"
    run_chunks(st, parts=parts)
    chunks = sorted(parts.glob("chunk_*.npy"))
    assert len(chunks) == 3
    chunks[0].write_bytes(chunks[0].read_bytes()[:100])  # truncated
    np.save(chunks[1], np.zeros((3, table.shape[1])))  # another shape
    rows, _ = run_chunks(st, parts=parts, resume=True)
    np.testing.assert_array_equal(rows, table)


def test_a_run_stopped_before_its_first_chunk_leaves_nothing(st, tmp_path, monkeypatch):
    montecarlo = sys.modules["lfwd_jax.montecarlo"]

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(montecarlo, "simulate_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_chunks(st, parts=tmp_path / "new" / "sub" / "s.csv.parts")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------- subprocesses

TOML = """
[soil]
model = "sawtooth+nearfield"
E_dyn_l = 8e7
E_dyn_u = 1.6e8
K_p = 8e7
[montecarlo]
seed = 3
[montecarlo.vary.soil]
E_dyn_l = { dist = "lognormal", median = 8e7, cov = 0.25 }
K_p = { dist = "uniform", low = 4e7, high = 2e8 }
"""


def _env(tmp):
    """The environment of an ``lfwd`` subprocess: the suite's XLA flags (tests/conftest.py: they change the
    compiled code, so a table compared bit for bit with this process's needs them), no device count (the
    command asks for one per core)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), LFWD_CACHE_DIR=str(tmp / "cache"))
    env["XLA_FLAGS"] = re.sub(r"--xla_force_host_platform_device_count=\d+", "", env.get("XLA_FLAGS", "")).strip()
    return env


@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mc_cli")
    (d / "mc.toml").write_text(TOML)
    return d


def test_resume_after_kill_gives_the_same_table(cli_dir):
    d = cli_dir
    args = MODULE + ["montecarlo", "mc.toml", "--samples", "6000", "--chunk-size", "250", "-q"]
    env = _env(d)
    full = subprocess.run(args + ["-o", "full.csv"], cwd=d, env=env, capture_output=True, text=True, timeout=300)
    assert full.returncode == 0, full.stderr
    assert not (d / "full.csv.parts").exists()  # removed once the table is in place
    proc = subprocess.Popen(args + ["-o", "part.csv"], cwd=d, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = d / "part.csv.parts" / "chunk_000000.npy"
    t0 = time.time()
    while not first.exists() and proc.poll() is None and time.time() - t0 < 240:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    chunks = sorted((d / "part.csv.parts").glob("chunk_*.npy"))
    assert 1 <= len(chunks) < 24, "the run was not interrupted part-way"
    assert not (d / "part.csv").exists()
    again = subprocess.run(args + ["-o", "part.csv", "--resume"], cwd=d, env=env, capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0, again.stderr
    assert (d / "part.csv").read_bytes() == (d / "full.csv").read_bytes()
    # Ctrl-C (SIGINT) part-way: exit status 130, one line that says how to continue, no table; then the same
    proc = subprocess.Popen(args + ["-o", "int.csv"], cwd=d, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    first = d / "int.csv.parts" / "chunk_000000.npy"
    t0 = time.time()
    while not first.exists() and proc.poll() is None and time.time() - t0 < 240:
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0] and "--resume" in lines[0] and "int.csv.parts" in lines[0], err
    assert not (d / "int.csv").exists()
    again = subprocess.run(args + ["-o", "int.csv", "--resume"], cwd=d, env=env, capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0, again.stderr
    assert (d / "int.csv").read_bytes() == (d / "full.csv").read_bytes()
    (d / "int.csv").unlink()
    header = (d / "full.csv").read_text().splitlines()[0].split(",")
    assert header[:6] == ["E_dyn_l", "K_p", "s_max_mm", "Evd_MN_m2", "s_over_v_ms", "buffer_force_max_N"]
    assert sorted(p.name for p in d.iterdir()) == ["cache", "full.csv", "mc.toml", "part.csv"]


CLI_BAD = {
    "samples_zero": (["--samples", "0"], TOML, "--samples"),
    "samples_beyond_the_draws": (["--samples", str(2**32 + 1)], TOML, "--samples"),
    "elasticities_beyond_the_samples": (["--samples", "10", "--elasticities", "11"], TOML,
                                        "--elasticities: must be in [1, 10] (the study's samples), got 11"),
    "seed_beyond_64_bits": (["--seed", str(2**63)], TOML, "--seed"),
    "seed_beyond_64_bits_in_the_file": ([], TOML.replace("seed = 3", f"seed = {2**63}"), "montecarlo.seed"),
    "montecarlo_not_a_table": ([], TOML.split("[montecarlo]")[0].replace("[soil]", "montecarlo = 3\n[soil]"), "montecarlo"),
    "series_file_is_another_output": (["--elasticities-csv", "out/sample_0.csv", "--series", "0", "--series-dir", "out"],
                                      TOML, "--series 0"),
    "json_inside_the_chunk_folder": (["--plot", "out/s.csv.parts/h.png"], TOML, "--plot"),
    "series_inside_the_chunk_folder": (["--series", "1", "--series-dir", "out/s.csv.parts/x"], TOML, "--series-dir"),
    "elasticities_of_a_rigid_soil": (["--elasticities", "3"], TOML.replace('model = "sawtooth+nearfield"',
                                     'model = "rigid"').replace("E_dyn_l = 8e7\nE_dyn_u = 1.6e8\nK_p = 8e7\n", "")
                                     .split("[montecarlo.vary.soil]")[0]
                                     + '[montecarlo.vary.device]\ndrop_height = { dist = "uniform", low = 0.5, high = 0.7 }\n',
                                     "--elasticities"),
    "unknown_dist": ([], TOML.replace('dist = "uniform"', 'dist = "weibull"'), "montecarlo.vary.soil.K_p.dist"),
    "field_missing": ([], TOML.replace("K_p = { dist", "E_dyn = { dist"), "montecarlo.vary.soil.E_dyn"),
    "not_pd": ([], TOML + '[montecarlo.correlation]\nnames = ["soil.E_dyn_l", "soil.K_p"]\nmatrix = [[1, 2], [2, 1]]\n',
               "montecarlo.correlation.matrix"),
    "wrt_unknown_field": (["--elasticities", "3", "--wrt", "soil.K_p,soil.nope"], TOML, "--wrt"),
    "wrt_zero_field": (["--tornado", "t.png", "--wrt", "device.buffer_precompression"], TOML, "--wrt"),
    "wrt_without_elasticities": (["--wrt", "all"], TOML, "--wrt"),
    "wrt_twice": (["--elasticities", "3", "--wrt", "soil.K_p,soil.K_p"], TOML, "--wrt"),
    "elasticities_csv_is_the_output": (["--elasticities-csv", "out/../out/s.csv"], TOML, "--elasticities-csv"),
    "elasticities_csv_suffix": (["--elasticities-csv", "e.txt"], TOML, "--elasticities-csv"),
    "distributed_without_cluster": (["--distributed"], TOML, "--distributed"),
    "process_id_out_of_range": (["--num-processes", "2", "--process-id", "2"], TOML, "--process-id"),
    "coordinator_without_port": (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], TOML,
                                 "--coordinator"),
}


@pytest.mark.parametrize("name", list(CLI_BAD))
def test_cli_bad_input(tmp_path, name):
    extra, text, field = CLI_BAD[name]
    (tmp_path / "s.toml").write_text(text)
    proc = subprocess.run(MODULE + ["montecarlo", "s.toml", "-o", "out/s.csv", "--json", "s.json"] + extra,
                          cwd=tmp_path, env=_env(tmp_path), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lfwd: error: ") and field in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "cache") == ["s.toml"]


@pytest.mark.slow  # the API's elasticities are checked above; this is the command line's copy of them, 45 s
def test_cli_writes_the_per_sample_elasticities(cli_dir, tmp_path):
    """--elasticities-csv: one row per sample with the API's elasticities of the same study (which the test
    above checks against finite differences), and the JSON's summary is theirs."""
    import json

    proc = subprocess.run(MODULE + ["montecarlo", str(cli_dir / "mc.toml"), "--samples", "40", "-o", "s.csv",
                                    "--json", "s.json", "--elasticities", "6", "--elasticities-csv", "e.csv", "-q"],
                          cwd=tmp_path, env=_env(tmp_path), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = (tmp_path / "e.csv").read_text().splitlines()
    assert lines[0] == "sample,dlnEvd_dln_E_dyn_l,dlnEvd_dln_K_p"
    got = np.loadtxt(tmp_path / "e.csv", delimiter=",", skiprows=1)
    assert got.shape == (6, 3) and np.array_equal(got[:, 0], np.arange(6))
    want = elasticities(study(lf.load(cli_dir / "mc.toml"), samples=40), samples=6)
    for j, k in enumerate(("E_dyn_l", "K_p")):
        np.testing.assert_allclose(got[:, 1 + j], want[k], rtol=1e-12)
        summary = json.loads((tmp_path / "s.json").read_text())["elasticities"][k]
        assert summary["n"] == 6 and summary["mean"] == pytest.approx(got[:, 1 + j].mean(), rel=1e-12)


SHARDED = """
import sys, numpy as np, jax
import lfwd_jax as lf
montecarlo = sys.modules["lfwd_jax.montecarlo"]
from lfwd_jax.montecarlo import run_chunks, study
montecarlo.QUICK_SAMPLES = 0  # a small study would run on one device (montecarlo._devices)
assert len(montecarlo._devices(quick=False)) == 4, jax.devices()
scen = lf.load(sys.argv[1])


def table(st):
    montecarlo._PROGRAMS.clear()
    rows, _ = run_chunks(st)
    keys = [k for k in montecarlo._PROGRAMS if k[0] == "compiled"]  # the chunk's simulation and draw
    assert len(keys) == 2 and all(k[2] == 4 for k in keys), keys  # the chunk programs ran on four devices
    return rows


np.save(sys.argv[2], table(study(scen, samples=37, chunk_size=10)))
# the accelerator path (GPUs): the whole chunk in one jit over the sharded samples, the dense event path
montecarlo._on_cpu = lambda: False
st = study(scen, samples=37, chunk_size=10)
np.savez(sys.argv[3], rows=table(st), e=montecarlo.elasticities(st, samples=5)["E_dyn_l"])
"""


def test_sharding_over_four_devices_equals_single_device(cli_dir, tmp_path):
    """Four XLA host devices give the single-device table bit for bit. The same subprocess then takes the
    branch of the programs for accelerators (``montecarlo._on_cpu`` patched to False): no CPU blocks, one jit
    over the samples sharded by XLA, and the dense event path (every sample the full step), which is what a
    GPU runs; its table and elasticities equal the CPU path's to round-off."""
    env = _env(tmp_path)
    env["XLA_FLAGS"] += " --xla_force_host_platform_device_count=4"
    out, accel = tmp_path / "sharded.npy", tmp_path / "accelerator.npz"
    proc = subprocess.run([sys.executable, "-c", SHARDED, str(cli_dir / "mc.toml"), str(out), str(accel)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    st = study(lf.load(cli_dir / "mc.toml"), samples=37, chunk_size=10)
    single, _ = run_chunks(st)
    np.testing.assert_array_equal(np.load(out), single)
    got = np.load(accel)  # the samples themselves to round-off too: XLA compiles their draw with other options
    np.testing.assert_allclose(got["rows"], single, rtol=1e-12, atol=0)
    np.testing.assert_allclose(got["e"], elasticities(st, samples=5)["E_dyn_l"], rtol=1e-10, atol=1e-14)


DISTRIBUTED = """
import sys
import lfwd_jax.cli as cli
import lfwd_jax.montecarlo as montecarlo
montecarlo.QUICK_SAMPLES = 0  # a small study would be computed whole by every process (montecarlo._devices)
sys.exit(cli.main(sys.argv[1:]))
"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_share_the_samples_and_resume_as_one(cli_dir, tmp_path):
    """``lfwd montecarlo --coordinator ... --num-processes 2 --process-id i``: two processes with two host
    devices each (jax.distributed.initialize, the chunk program sharded over the four devices of both)
    give the single-process table, and resume from the parts process 0 finds: of the parts of a run, chunk 1
    is removed and chunk 0 marked (its s_max set to 123 mm). Both processes must then skip chunk 0 and
    compute chunks 1-3 in step (a process that ran other chunks would hang in the sharded program, or
    leave rows wrong), and process 0 alone writes the outputs, with the marked rows as it found them."""
    st = study(lf.load(cli_dir / "mc.toml"), samples=37, chunk_size=10)
    parts = tmp_path / "dist.csv.parts"
    single, _ = run_chunks(st, parts=parts)
    (parts / "chunk_000001.npy").unlink()
    marked = np.load(parts / "chunk_000000.npy")
    col = len(st.columns) + list(OUTPUT_KEYS).index("s_max_mm")
    marked[:, col] = 123.0
    np.save(parts / "chunk_000000.npy", marked)
    env = _env(tmp_path)
    coordinator = f"localhost:{_free_port()}"
    args = [sys.executable, "-c", DISTRIBUTED, "montecarlo", str(cli_dir / "mc.toml"), "--samples", "37",
            "--chunk-size", "10", "-o", "dist.csv", "--json", "dist.json", "--resume", "-q",
            "--coordinator", coordinator, "--num-processes", "2"]
    procs = [subprocess.Popen(args + ["--process-id", str(i)], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in (1, 0)]
    try:
        outs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), outs
    got = np.loadtxt(tmp_path / "dist.csv", delimiter=",", skiprows=1)
    expected = single.copy()
    expected[:10, col] = 123.0
    np.testing.assert_array_equal(got, expected)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "cache") == ["dist.csv", "dist.json"]


def test_kept_series_is_the_full_simulation_of_the_sample(st, table):
    from lfwd_jax.montecarlo import series_of

    d = len(st.names)
    res = series_of(st, table[2, :d])
    assert res.series["zp"].shape == (1, st.options.n_steps + 1)
    assert float(res.evaluation["s_max_mm"][0]) == pytest.approx(table[2, d + OUTPUT_KEYS.index("s_max_mm")], rel=1e-9)
    with pytest.raises(lf.ParameterError, match="keep_series"):
        lf.montecarlo(st.scenario, samples=3, vary=VARY, keep_series=(5,))


def test_cli_writes_the_series_of_the_samples_asked_for(cli_dir, tmp_path):
    """--series I,J: each sample's full simulation beside the table, its plate displacement peaking at the
    table's s_max (grid maximum against the in-step refinement: within the step's travel) and its CSV what
    lfwd simulate writes for that sample's parameters (to round-off: this process has other XLA flags); bad
    indices are one-line errors with no output."""
    import csv

    from lfwd_jax.montecarlo import series_of

    args = MODULE + ["montecarlo", str(cli_dir / "mc.toml"), "--samples", "40", "-q", "-o", "out/s.csv"]
    proc = subprocess.run(args + ["--series", "3,17"], cwd=tmp_path, env=_env(tmp_path), capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (tmp_path / "out" / "s_series").iterdir()) == ["sample_17.csv", "sample_3.csv"]
    with open(tmp_path / "out" / "s.csv") as fh:
        rows = list(csv.DictReader(fh))
    st = study(lf.load(cli_dir / "mc.toml"), samples=40)
    for i in (3, 17):
        path = tmp_path / "out" / "s_series" / f"sample_{i}.csv"
        with open(path) as fh:
            series = list(csv.DictReader(fh))
        assert float(series[0]["time_s"]) == 0.0 and len(series) == st.options.n_steps + 1
        zp = np.array([float(r["plate_displacement_m"]) for r in series])
        vp = np.array([abs(float(r["plate_velocity_m_s"])) for r in series])
        s_max = float(rows[i]["s_max_mm"]) / 1e3
        assert zp.max() <= s_max * (1 + 1e-9) and s_max - zp.max() <= vp.max() * st.options.dt
        theta = [float(rows[i][c]) for c in st.columns]
        expected = tmp_path / f"expected_{i}.csv"
        series_of(st, theta).write_csv_to(expected)
        got, want = (np.loadtxt(f, delimiter=",", skiprows=1) for f in (path, expected))
        assert path.read_text().splitlines()[0] == expected.read_text().splitlines()[0]
        err = np.abs(got - want) / np.maximum(np.abs(want).max(axis=0), 1e-300)  # other XLA flags: round-off
        assert err.max() < 1e-12, (np.unravel_index(err.argmax(), err.shape), err.max())
    for extra, field in ((["--series", "3,40"], "--series"), (["--series", "a"], "--series"),
                         (["--series", "-1"], "--series"), (["--series-dir", "x"], "--series-dir")):
        out = tmp_path / "bad"
        proc = subprocess.run(args[:-1] + [str(out / "s.csv")] + extra, cwd=tmp_path, env=_env(tmp_path),
                              capture_output=True, text=True, timeout=120)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and field in lines[0], proc.stderr
        assert not out.exists()


def test_samples_with_a_softer_unloading_branch_heave_back_and_are_counted():
    """E_dyn_u < E_dyn_l is a valid saw-tooth soil, but the unloading line is then flatter than the loading
    one, so the plate ends above its start: the permanent set has the sign of E_dyn_u - E_dyn_l, sample by
    sample. The summary counts those samples in a warning (as lf.run's Result warns for one run), and the
    samples whose s_max lies outside a load plate test's range (moduli typed in MPa)."""
    sc = lf.from_dict({**BASE, "montecarlo": {"vary": {"soil": {
        "E_dyn_l": {"dist": "lognormal", "median": 1.6e8, "cov": 0.3}}}}})
    res = lf.montecarlo(sc, samples=48, seed=3)
    soft = res.table["E_dyn_l"] > BASE["soil"]["E_dyn_u"]
    assert 0 < soft.sum() < soft.size
    assert np.all(res.table["permanent_set_mm"][soft] < 0) and np.all(res.table["permanent_set_mm"][~soft] > 0)
    assert res.warnings == res.summary_dict()["warnings"] and len(res.warnings) == 1
    assert res.warnings[0].startswith(f"{soft.sum()} of 48 samples have E_dyn_u < E_dyn_l")
    assert f"warning: {res.warnings[0]}" in res.summary()

    mpa = lf.from_dict({"soil": {"model": "sawtooth+nearfield", "E_dyn_l": 80, "E_dyn_u": 160, "K_p": 80},
                        "montecarlo": {"vary": {"soil": {"K_p": {"dist": "uniform", "low": 60, "high": 100}}}}})
    res = lf.montecarlo(mpa, samples=8)
    assert [w.split(" samples")[0] for w in res.warnings] == ["8 of 8"] and "Pa (8e7, not 80)" in res.warnings[0]


def test_the_summary_is_that_of_the_table(st, table):
    """Count, means, std, the standard error of the mean and the percentiles of every output, against
    numpy on the table's columns (a nan, as a sample without an uplift gives, is left out)."""
    from lfwd_jax.montecarlo import PERCENTILES, _result

    rows = np.array(table, float)
    d = len(st.names)
    rows[3, d + OUTPUT_KEYS.index("contact_duration_s")] = np.nan
    res = _result(st, rows, 123.0)
    summ = res.summary_dict()
    assert summ["count"] == len(rows) and summ["throughput_sims_per_s"] == 123.0
    for j, k in enumerate(OUTPUT_KEYS):
        x = rows[:, d + j]
        x = x[np.isfinite(x)]
        e = summ["outputs"][k]
        assert e["n_finite"] == len(x) == (len(rows) - 1 if k == "contact_duration_s" else len(rows))
        assert e["mean"] == pytest.approx(x.mean(), rel=1e-13, abs=1e-300)
        assert e["std"] == pytest.approx(x.std(), rel=1e-12, abs=1e-300)
        assert e["sem"] == pytest.approx(np.sqrt(np.sum((x - x.mean()) ** 2) / (len(x) - 1) / len(x)), rel=1e-12, abs=1e-300)
        for q in PERCENTILES:
            assert e[f"p{q}"] == pytest.approx(np.quantile(x, q / 100), rel=1e-13, abs=1e-300)


def test_lf_montecarlo_is_the_module_and_runs_the_study():
    """``lf.montecarlo(...)`` runs a study, and ``lfwd_jax.montecarlo`` is still the module with its names
    (the function of the same name used to shadow it, so ``import lfwd_jax.montecarlo as mc`` bound the
    function and ``mc.study`` failed)."""
    import inspect

    import lfwd_jax.montecarlo as mc

    assert mc is lf.montecarlo is sys.modules["lfwd_jax.montecarlo"]
    assert mc.study is study and mc.CPU_BATCH > 0 and callable(mc)
    assert list(inspect.signature(lf.montecarlo).parameters)[:2] == ["scenario", "samples"]
    res = lf.montecarlo(scenario({"vary": VARY, "seed": 5}), samples=3)
    assert isinstance(res, lf.MonteCarloResult) and res.count == 3


def test_dt_is_checked_at_the_mixed_corners():
    """The fastest decay of a plate on a lumped soil, about C/M, is largest at a large C with a small plate:
    a corner that neither the all-low nor the all-high samples reach (there dt * rate is 0.2 and 0.6)."""
    base = lf.from_dict({"soil": {"model": "lumped", "K": 2e7, "C": 1e5}})
    vary = {"soil": {"C": {"dist": "uniform", "low": 3e4, "high": 4e5}},
            "device": {"plate_mass": {"dist": "uniform", "low": 5.0, "high": 60.0}}}
    st = study(base, vary=vary, samples=4000, chunk_size=4000, dt=1e-4)
    with pytest.raises(lf.ScenarioError) as exc:
        check_samples(st)
    assert exc.value.field == "montecarlo.dt" and "decaying" in str(exc.value), str(exc.value)


def test_the_dt_error_names_the_limit_of_every_corner():
    """The corners fail at different dt; the error names the smallest limit, so that dt just below it passes
    and just above it fails. (The corners were checked in order, and the first that failed named its own
    limit: for this box, benchmarks/montecarlo.py's, 3.19e-4 s at dt = 5e-4 s and 2.81e-4 s at 3e-4 s,
    where every corner accepts only 1.82e-4 s.)"""
    vary = {"soil": {"E_dyn_l": {"dist": "lognormal", "median": 8e7, "cov": 0.25},
                     "E_dyn_u": {"dist": "lognormal", "median": 1.6e8, "cov": 0.25},
                     "K_p": {"dist": "uniform", "low": 4e7, "high": 2e8}}}
    base = study(scenario({"vary": vary, "samples": 4096, "seed": 1}))

    def check(dt):
        check_samples(dataclasses.replace(base, options=base.options.replace(dt=dt), dt_source="scenario"))

    limits = set()
    for dt in (5e-4, 3e-4):
        with pytest.raises(lf.ScenarioError) as exc:
            check(dt)
        limits.add(float(re.search(r"dt must be <= ([0-9.e+-]+) s", str(exc.value)).group(1)))
    assert len(limits) == 1, limits
    limit = limits.pop()
    check(0.99 * limit)
    with pytest.raises(lf.ScenarioError):
        check(1.01 * limit)


def test_a_default_dt_too_coarse_for_the_box_is_refined():
    """Stiff soils (periods under 2 ms) and no montecarlo.dt: the study runs at the largest 1e-4 s / k that
    every corner accepts instead of failing on a step the user never chose; its figures agree with the
    event-located reference solver. A dt the user gives is checked, never changed."""
    stiff = {"soil": {"model": "sawtooth+nearfield", "E_dyn_l": 5e8, "E_dyn_u": 1e9, "K_p": 8e8}}
    vary = {"soil": {"E_dyn_l": {"dist": "lognormal", "median": 5e8, "cov": 0.5},
                     "K_p": {"dist": "uniform", "low": 6e8, "high": 1.2e9}}}  # needs dt <= 7.5e-5 s
    st = study(lf.from_dict(stiff), vary=vary, samples=300, seed=2)
    assert st.dt_source == "default" and st.options.dt == 1e-4
    with pytest.raises(lf.ScenarioError) as exc:  # the same box at a given dt of 1e-4 s
        check_samples(study(lf.from_dict(stiff), vary=vary, samples=300, seed=2, dt=1e-4))
    assert exc.value.field == "montecarlo.dt"
    limit = float(re.search(r"dt must be <= ([0-9.e+-]+) s", str(exc.value)).group(1))
    refined = check_samples(st)
    k = round(1e-4 / refined.options.dt)
    assert refined.dt_source == "refined" and refined.options.dt == pytest.approx(1e-4 / k, rel=1e-15)
    assert refined.options.dt <= limit * (1 + 1e-3) < 1e-4 / (k - 1)  # the largest such step
    assert check_samples(refined) == refined  # passes its own check (and is no longer the default)
    rows, _ = run_chunks(refined)
    d = len(refined.names)
    for i in (0, 1):
        device, soil = _models(refined, [float(v) for v in rows[i, :d]])
        device, soil = dataclasses.replace(device), dataclasses.replace(soil)
        ref = reference(soil, device, refined.options)
        got = dict(zip(OUTPUT_KEYS, rows[i, d:]))
        assert abs(got["s_max_mm"] * 1e-3 / ref["s_max"] - 1) < 1e-6
        assert abs(got["buffer_force_max_N"] / ref["Fb_max"] - 1) < 1e-6
    res = lf.montecarlo(lf.from_dict(stiff), vary=vary, samples=300, seed=2)
    summary = res.summary_dict()
    assert summary["dt_s"] == refined.options.dt and summary["dt_source"] == "refined"
    assert "refined" in res.summary().splitlines()[0]
    np.testing.assert_array_equal(res.table["s_max_mm"], rows[:, d])
    plain = lf.montecarlo(scenario({"vary": VARY, "seed": 5}), samples=3).summary_dict()
    assert plain["dt_s"] == 1e-4 and plain["dt_source"] == "default"


def test_studies_that_differ_in_the_seventh_digit_do_not_share_chunks():
    """The fingerprint that --resume compares holds each distribution's parameters in full ("%g" kept six
    digits: 8.123456e7 and 8.1234567e7 were one study)."""
    def fp(median):
        return study(scenario({"vary": {"soil": {"E_dyn_l": {"dist": "lognormal", "median": median, "cov": 0.25}}}}))

    assert fp(8.123456e7).fingerprint() != fp(8.1234567e7).fingerprint()
    assert fp(8e7).dists[0].describe() == "lognormal(median=8e+07, cov=0.25)"
