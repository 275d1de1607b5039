"""``lf.run_reduced_many``: many drops in one scan, with the event code run only for the samples that need it.

Checked against the per-sample path ``lf.run_reduced`` (itself tested against ``lf.run`` and the
event-located reference solver in test_montecarlo.py and test_reference.py): the same figures for the cone,
saw-tooth, near-field and lumped soils, for several drops, a caught weight and smooth switching (which takes
the full step everywhere); the same figures whatever the other samples of the batch are (exactly); the
dense variant; forward- and reverse-mode derivatives against central differences.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lfwd_jax as lf
from lfwd_jax.api import run_reduced, run_reduced_many
from lfwd_jax.solver import EVENT_GROUP

OPT = lf.Options(dt=1e-4, duration=0.04)
KEYS = ("s_max_mm", "Evd_MN_m2", "s_over_v_ms", "plate_velocity_max_m_s", "buffer_force_max_N",
        "soil_force_max_N", "plate_acceleration_max_m_s2", "contact_duration_s", "n_uplifts", "permanent_set_mm")


def _batch(model, n, seed, **fixed):
    """n soils of type ``model`` with moduli and K_p spread over a factor of about 3, poisson on both sides
    of 1/3; the first EVENT_GROUP + 3 samples are one and the same, so that more than a group switches in the
    same step."""
    rng = np.random.default_rng(seed)
    fields = {f.name for f in dataclasses.fields(model)}
    values = {}
    for name, (lo, hi) in {"E_dyn": (4e7, 1.5e8), "E_dyn_l": (4e7, 1.2e8), "E_dyn_u": (1.2e8, 3e8),
                           "K_p": (5e7, 2e8), "poisson": (0.2, 0.45), "K": (1e7, 6e7), "C": (1e4, 6e4)}.items():
        if name in fields and name not in fixed:
            v = rng.uniform(lo, hi, n)
            v[: EVENT_GROUP + 3] = v[0]
            values[name] = v
    for name in fields - set(values):
        f = next(f for f in dataclasses.fields(model) if f.name == name)
        if f.metadata.get("static"):
            continue
        default = fixed.get(name, f.default)
        values[name] = np.full(n, float(default))
    members = [model(**{k: float(v[i]) for k, v in values.items()}) for i in range(n)]
    stacked = model(**{k: jnp.asarray(v) for k, v in values.items()})
    return members, stacked


def _per_sample(device, members, options):
    return [{k: np.asarray(v) for k, v in run_reduced(device, s, options).items()} for s in members]


def _assert_equal_figures(many, singles, rtol=1e-9):
    for i, ev in enumerate(singles):
        for k in KEYS:
            a, b = np.asarray(many[k])[:, i], ev[k]
            np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-300, err_msg=f"sample {i}, {k}")


CASES = {
    "sawtooth+nearfield": (lf.SawToothNearField, {}, OPT),
    "nearfield": (lf.NearField, {}, OPT),
    "sawtooth, 3 drops": (lf.SawTooth, {}, OPT.replace(drops=3)),
    "cone, caught": (lf.Cone, {}, OPT.replace(catch=True, duration=0.05)),
    "sawtooth, smooth switching (no short path)": (lf.SawTooth, {}, OPT.replace(switching="smooth")),
    "lumped": (lf.Lumped, {}, OPT),
}


@pytest.mark.parametrize("case", list(CASES))
def test_many_equals_per_sample(case):
    model, fixed, options = CASES[case]
    device = lf.Device()
    members, stacked = _batch(model, 20, seed=len(case), **fixed)
    many = jax.jit(lambda s: run_reduced_many(device, s, options))(stacked)
    singles = _per_sample(device, members[EVENT_GROUP:], options)  # the repeated sample once, and the others
    _assert_equal_figures({k: np.asarray(v)[:, EVENT_GROUP:] for k, v in many.items()}, singles)
    for k in KEYS:  # the samples that switched together in one step got the same numbers
        v = np.asarray(many[k])[:, : EVENT_GROUP + 3]
        np.testing.assert_array_equal(v, np.broadcast_to(v[:, :1], v.shape), err_msg=k)
    s_max = np.asarray(many["s_max_mm"])[0]
    assert np.unique(s_max).size > 5  # the batch is not degenerate


def test_sparse_equals_dense_and_neighbours_do_not_matter():
    device = lf.Device()
    members, stacked = _batch(lf.SawToothNearField, 20, seed=3)
    f = jax.jit(lambda s, sparse: run_reduced_many(device, s, OPT, sparse=sparse), static_argnums=1)
    sparse, dense = f(stacked, True), f(stacked, False)
    for k in KEYS:
        np.testing.assert_allclose(np.asarray(sparse[k]), np.asarray(dense[k]), rtol=1e-12, atol=1e-300, err_msg=k)
    # the last 9 samples again, in reverse order and beside other neighbours: bit for bit the same numbers
    _, others = _batch(lf.SawToothNearField, 20, seed=4)
    order = np.arange(19, 10, -1)
    mixed = jax.tree.map(lambda a, b: jnp.concatenate([a[order], b[9:]]), stacked, others)
    again = f(mixed, True)
    for k in KEYS:
        np.testing.assert_array_equal(np.asarray(again[k])[:, :9], np.asarray(sparse[k])[:, order], err_msg=k)


def test_derivatives_against_central_differences():
    device = lf.Device()
    _, stacked = _batch(lf.SawToothNearField, 12, seed=5)

    def log_evd(scale):  # d ln Evd / d ln E_dyn_l of every sample, and of their sum
        soil = dataclasses.replace(stacked, E_dyn_l=stacked.E_dyn_l * jnp.exp(scale))
        return jnp.log(run_reduced_many(device, soil, OPT)["Evd_MN_m2"][0])

    zero = jnp.zeros(12)
    _, tangent = jax.jit(lambda x, t: jax.jvp(log_evd, (x,), (t,)))(zero, jnp.ones(12))
    h = 1e-4
    f = jax.jit(log_evd)
    fd = (np.asarray(f(zero + h)) - np.asarray(f(zero - h))) / (2 * h)
    np.testing.assert_allclose(np.asarray(tangent), fd, atol=2e-5)  # each sample depends on its own scale only
    assert np.all(np.abs(fd) > 0.1)


def test_records_ended_at_the_s_max_step_keep_s_max_and_its_derivative():
    """``s_max_only`` gives the step in which s_max is reached: the grid maximum of lf.run's zp series is one of
    its ends. A record ended there (``steps``, what the Monte Carlo elasticities do) has the whole record's
    s_max and d s_max / d E_dyn_l bit for bit; one step earlier the latest sample loses its peak. s_max
    alone equals s_max among all the figures (to round-off: the other peaks are not refined)."""
    device = lf.Device()
    members, stacked = _batch(lf.SawToothNearField, 12, seed=7)
    steps = np.asarray(jax.jit(lambda s: run_reduced_many(device, s, OPT, s_max_only=True))(stacked)["s_max_step"])[0]
    for i, soil in enumerate(members):
        zp = np.asarray(lf.run(device, soil, OPT, keep=("zp",))[0]["zp"])[0]
        assert int(np.argmax(zp)) in (steps[i] - 1, steps[i]), i
    assert 0 < steps.max() < OPT.n_steps // 2  # the peak comes early in a 40 ms record

    @jax.jit
    def s_max(n):
        def f(scale):
            soil = dataclasses.replace(stacked, E_dyn_l=stacked.E_dyn_l * jnp.exp(scale))
            return run_reduced_many(device, soil, OPT, steps=n, s_max_only=True)["s_max_mm"][0]

        return jax.jvp(f, (jnp.zeros(12),), (jnp.ones(12),))

    whole, ended, early = s_max(OPT.n_steps), s_max(steps.max()), s_max(steps.max() - 1)
    all_figures = jax.jit(lambda s: run_reduced_many(device, s, OPT))(stacked)["s_max_mm"]
    np.testing.assert_allclose(np.asarray(whole[0]), np.asarray(all_figures)[0], rtol=1e-14)
    for a, b in zip(whole, ended):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    latest = np.flatnonzero(steps == steps.max())
    assert np.all(np.asarray(early[0])[latest] < np.asarray(whole[0])[latest])
    others = steps < steps.max() - 1
    np.testing.assert_array_equal(np.asarray(early[1])[others], np.asarray(whole[1])[others])


def test_dense_records_ended_at_the_s_max_step_keep_its_derivative():
    """The same on the dense path (``sparse=False``, what a GPU runs): the steps equal the sparse path's, and
    the ended record's s_max and its tangent are the whole record's bit for bit."""
    device = lf.Device()
    _, stacked = _batch(lf.SawToothNearField, 14, seed=8)
    steps = {sparse: np.asarray(jax.jit(lambda s: run_reduced_many(device, s, OPT, sparse=sparse, s_max_only=True))(
        stacked)["s_max_step"])[0] for sparse in (True, False)}
    np.testing.assert_array_equal(steps[False], steps[True])
    assert np.unique(steps[False]).size > 1

    @jax.jit
    def s_max(n):
        def f(scale):
            soil = dataclasses.replace(stacked, K_p=stacked.K_p * jnp.exp(scale))
            return run_reduced_many(device, soil, OPT, sparse=False, steps=n, s_max_only=True)["s_max_mm"][0]

        return jax.jvp(f, (jnp.zeros(14),), (jnp.ones(14),))

    for a, b in zip(s_max(OPT.n_steps), s_max(steps[False].max())):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_leaves_of_different_batch_shapes_are_an_error():
    soil = lf.SawToothNearField(E_dyn_l=jnp.ones((2, 3)) * 8e7, E_dyn_u=1.6e8, K_p=8e7)
    with pytest.raises(lf.ParameterError, match="device/soil"):
        run_reduced_many(lf.Device(), soil, OPT)


def test_propagators_of_a_batch_against_scipy_expm():
    """The batched propagators (elementwise along the lanes, solver.expm_lanes) against scipy.linalg.expm and
    the per-sample solver.expm_fixed, for the four mode matrices of sampled saw-tooth + near-field soils at
    two steps (the stiff near-field node makes rate dt up to ~10 here)."""
    from scipy.linalg import expm

    from lfwd_jax.api import batched_system
    from lfwd_jax.solver import N_STATE, _modes, expm_fixed, propagators_many
    from lfwd_jax.system import mode_matrix

    _, stacked = _batch(lf.SawToothNearField, 12, seed=6)
    _, system = batched_system(lf.Device(), stacked)
    for dt in (1e-4, 2e-4):
        options = OPT.replace(dt=dt)
        tables = np.asarray(jax.jit(lambda s: propagators_many(s, options))(system))
        assert tables.shape == (12, 4, N_STATE, 7)
        for i in (0, 5, 11):
            one = jax.tree.map(lambda x: x[i], system)
            for m, (c, b) in enumerate(_modes()):
                A = np.asarray(mode_matrix(one, c, b))
                exact = expm(A * dt)[:N_STATE]
                scale = np.abs(exact).max(axis=1, keepdims=True)
                np.testing.assert_allclose(tables[i, m] / scale, exact / scale, rtol=0, atol=1e-12)
                fixed = np.asarray(expm_fixed(A, dt, options.squarings))[:N_STATE]
                np.testing.assert_allclose(tables[i, m] / scale, fixed / scale, rtol=0, atol=1e-14)


def test_expm_lanes_top_rows_equal_the_full_computation():
    """expm_lanes(rows=N_STATE) computes only the rows with nonzero rates (the constant's and the plastic
    offset's rows of the augmented matrix are zero); the terms it leaves out are exact zeros, so its result
    must equal the top rows of the full computation, and the full one's bottom rows are [0 | I]. Bit for bit
    at LLVM level 0 (the suite's) and on the AVX-512 host at level 2; on the AVX2 host at level 2 one entry
    of 315 came out one ulp off (the two are separate programs, which XLA vectorises differently), so the
    comparison allows 2 ulp."""
    from lfwd_jax.api import batched_system
    from lfwd_jax.solver import N_STATE, _modes, expm_lanes
    from lfwd_jax.system import mode_matrix

    _, stacked = _batch(lf.SawToothNearField, 9, seed=11)
    _, system = batched_system(lf.Device(), stacked)
    for c, b in _modes():
        lanes = jnp.moveaxis(jax.vmap(lambda s: mode_matrix(s, c, b))(system), 0, -1)  # (7, 7, B)
        n = lanes.shape[0]
        assert np.all(np.asarray(lanes[N_STATE:]) == 0.0)
        full = np.asarray(expm_lanes(lanes, 2e-4, OPT.squarings))
        top = np.asarray(expm_lanes(lanes, 2e-4, OPT.squarings, rows=N_STATE))
        assert top.shape == (N_STATE, n, lanes.shape[-1])
        np.testing.assert_array_max_ulp(top, full[:N_STATE], maxulp=2)
        eye = np.broadcast_to(np.eye(n)[N_STATE:, :, None], full[N_STATE:].shape)
        np.testing.assert_array_equal(full[N_STATE:], eye)


def test_the_event_group_is_one_vector_of_the_host(tmp_path):
    """EVENT_GROUP: 8 float64 lanes where the CPU has AVX-512 (avx512f in /proc/cpuinfo's flags), else 4;
    4 where the flags cannot be read."""
    from lfwd_jax.solver import _vector_doubles

    for flags, lanes in (("fpu sse2 avx avx2 fma", 4), ("fpu avx2 avx512f avx512dq avx512vl", 8),
                         ("fpu avx2 avx512_bf16x", 4), ("fpu avx2 avx512fp16x", 4)):
        f = tmp_path / "cpuinfo"
        f.write_text(f"processor\t: 0\nmodel name\t: x\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t\t: {flags}\n")
        assert _vector_doubles(str(f)) == lanes, flags
    assert _vector_doubles(str(tmp_path / "missing")) == 4
    assert EVENT_GROUP in (4, 8)
