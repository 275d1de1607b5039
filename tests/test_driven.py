"""Load-driven mode (lfwd_jax.driven) against an independent scipy solve_ivp solution with located
reversals, the full drop simulation driven by its own buffer force, the static limit and finite
differences."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lfwd_jax as lf
from lfwd_jax.driven import DRIVEN_SERIES, default_substeps, run_driven
from conftest import E_L, E_U, K_P, ref_params, standard_soils
from reference_driven import reference_driven

DEVICE = lf.Device()
FS = 5e3  # Hz, the pulse tests' sampling rate
N = 200  # 40 ms
T_PULSE = 0.016
F_PEAK = 7070.0
ALL = ("zp", "vp", "ap", "zn", "vn", "Fs", "zpl", "branch", "n_reversals")


def half_sine(n=N, fs=FS, T=T_PULSE, F0=F_PEAK):
    t = np.arange(n) / fs
    return np.where(t < T, F0 * np.sin(np.pi * t / T), 0.0)


_CACHE = {}
_REF = {}


def reference(name):
    """reference_driven for the half-sine on one of the standard soils, cached."""
    if name not in _REF:
        _REF[name] = reference_driven(ref_params(DEVICE, standard_soils()[name]), half_sine(), FS)
    return _REF[name]


def driven(soil, force, fs, substeps=None, keep=ALL):
    key = (repr(soil), fs, substeps, keep, np.asarray(force).tobytes())
    if key not in _CACHE:
        _CACHE[key] = lf.simulate_driven(soil, force, fs, DEVICE, substeps, keep)
    return _CACHE[key]


PULSE_SOILS = ("cone", "sawtooth", "nearfield", "sawtooth+nearfield")


@pytest.mark.parametrize("name", PULSE_SOILS)
def test_half_sine_matches_solve_ivp(name):
    soil = standard_soils()[name]
    F = half_sine()
    ref = reference(name)
    out = driven(soil, F, FS)
    scale = np.max(np.abs(ref["zp"]))
    err = np.max(np.abs(out["zp"] - ref["zp"])) / scale
    err_v = np.max(np.abs(out["vp"] - ref["vp"])) / np.max(np.abs(ref["vp"]))
    err_n = np.max(np.abs(out["zn"] - ref["zn"])) / scale
    assert err < 1e-8 and err_v < 1e-7 and err_n < 1e-8, (err, err_v, err_n)
    assert int(out["n_reversals"][-1]) == ref["n_reversals"] >= 3
    # the acceleration from the equation of motion at the samples
    p = ref_params(DEVICE, soil)
    np.testing.assert_allclose(out["ap"], (F - out["Fs"]) / p["M"], rtol=1e-12, atol=1e-9 * np.max(np.abs(out["ap"])))


def test_reversal_error_falls_with_the_substeps():
    """Between reversals the steps are exact; the error of a located reversal depends on where it falls in
    its step (the tail redone in the new branch), so it falls with the step, not smoothly (docs/driven.md)."""
    soil = standard_soils()["sawtooth"]
    F = half_sine()
    ref = reference("sawtooth")
    errs = []
    for sub in (1, default_substeps(FS)):  # steps of 200 us and 20 us
        out = driven(soil, F, FS, substeps=sub)
        errs.append(np.max(np.abs(out["zp"] - ref["zp"])) / np.max(ref["zp"]))
    assert 1e-7 < errs[0] < 1e-4 and errs[1] < errs[0] / 100, errs


@pytest.fixture(scope="module")
def drop_record():
    """The full drop simulation (weight caught after its rebound) at dt = 5 us, 40 ms."""
    soil = lf.SawToothNearField(E_dyn_l=E_L, E_dyn_u=E_U, K_p=K_P)
    opts = lf.Options(dt=5e-6, duration=0.04, catch=True)
    series, _ = lf.run(DEVICE, soil, opts, keep=("zp", "vp", "ap", "Fb", "Fs"))
    return soil, opts, {k: np.asarray(v[0]) for k, v in series.items()}


def test_driven_by_the_buffer_force_reproduces_the_drop(drop_record):
    """Driving the plate with the buffer force of a drop simulation gives back the drop's plate motion, to
    the accuracy of the piecewise-linear force; the error falls as the sampling gets finer. (It is largest
    just after the uplift, where the force has a kink inside a sample interval.)"""
    soil, opts, full = drop_record
    errs = {}
    for stride in (10, 2):  # 20 and 100 kHz
        fs = 1.0 / (opts.dt * stride)
        out = driven(soil, full["Fb"][::stride], fs)
        errs[stride] = {k: np.max(np.abs(out[k] - full[k][::stride])) / np.max(np.abs(full[k])) for k in ("zp", "vp", "ap")}
    assert errs[10]["zp"] < 2e-5 and errs[10]["vp"] < 2e-4 and errs[10]["ap"] < 5e-4, errs
    for k in ("zp", "vp", "ap"):
        assert errs[2][k] < errs[10][k] / 5, errs


def _recorded(full, stride, shift):
    """The drop's series as a record sampled every ``stride`` steps, the impact ``shift`` steps after its
    first sample (zero before the impact)."""
    idx = np.arange(7000 // stride) * stride - shift
    return {k: np.where(idx >= 0, v[np.clip(idx, 0, None)], 0.0) for k, v in full.items()}, idx


def test_onset_resolves_the_impact_inside_a_sample_interval(drop_record):
    """With the impact time given, the buffer force's jump there (c v) is no longer spread over the sample
    interval it falls in: before the uplift, the error against the drop no longer depends on where in its
    interval the impact falls, and what is left is the piecewise-linear force's own, second order in the
    sampling interval (2 against 5 kHz: 6.25x). Without the onset an impact just after a sample costs tens
    of times more (16x at 2 kHz, 42x at 5 kHz). Force samples before the onset are not used; the onset is differentiable."""
    soil, opts, full = drop_record
    dt = opts.dt
    t_up = np.flatnonzero(full["Fb"] > 0)[-1] * dt
    err = {}
    for stride in (40, 100):  # 5 and 2 kHz
        fs = 1.0 / (dt * stride)
        for j in (1, stride // 2, stride - 1):  # the impact just after a sample, midway, just before one
            rec, idx = _recorded(full, stride, 5 * stride + j)
            before = (idx >= 0) & (idx * dt < t_up - 1e-3)
            for onset in (None, (5 * stride + j) * dt):
                out = driven(soil, rec["Fb"], fs, keep=("zp", "ap")) if onset is None else \
                    lf.simulate_driven(soil, rec["Fb"], fs, DEVICE, keep=("zp", "ap"), onset=onset)
                err[stride, j, onset is None] = max(np.max(np.abs(out[k] - rec[k])[before]) / np.max(np.abs(full[k]))
                                                    for k in ("zp", "ap"))
    for stride in (40, 100):
        with_onset = [err[stride, j, False] for j in (1, stride // 2, stride - 1)]
        assert max(with_onset) < 1.05 * min(with_onset), with_onset
        assert err[stride, 1, True] > 10 * err[stride, 1, False], err
    assert 4.5 < err[100, 50, False] / err[40, 20, False] < 8.0, err
    assert err[40, 20, False] < 2e-3, err
    # samples before the onset are not used
    rec, _ = _recorded(full, 40, 213)
    noisy = rec["Fb"] + np.where(np.arange(rec["Fb"].size) < 5, 300.0, 0.0)
    a = lf.simulate_driven(soil, rec["Fb"], 5e3, DEVICE, keep=("ap",), onset=213 * dt)["ap"]
    b = lf.simulate_driven(soil, noisy, 5e3, DEVICE, keep=("ap",), onset=213 * dt)["ap"]
    np.testing.assert_array_equal(a, b)
    assert np.all(a[:6] == 0.0) and a[6] != 0.0
    # d/d onset against central differences
    F = jnp.asarray(rec["Fb"])
    f = lambda t: run_driven(DEVICE, soil, F, 5e3, 10, ("zp", "ap"), onset=t)["ap"]  # noqa: E731
    t0, h = 213 * dt, 1e-7
    fd = (np.asarray(f(t0 + h)) - np.asarray(f(t0 - h))) / (2 * h)
    assert np.max(np.abs(np.asarray(jax.jacfwd(f)(t0)) - fd)) < 1e-5 * np.max(np.abs(fd))
    with pytest.raises(lf.ParameterError, match="driven.onset"):
        lf.simulate_driven(soil, rec["Fb"], 5e3, DEVICE, onset=rec["Fb"].size / 5e3)


def test_cubic_force_follows_the_drop_through_the_uplift(drop_record):
    """The drop's own buffer force sampled at 5 and 2 kHz drives the plate with the impact time given: joined
    by the cubic (driven.cubic_nodes) instead of lines, the plate's motion over the whole record, the uplift
    included, comes out 50 to 80 times closer to the drop's, and its error falls faster than second order
    (2.5^2 = 6.25 between the rates). The line's error was largest just after the uplift, where
    the force's kink falls inside an interval. The onset's derivative holds with the cubic too."""
    soil, opts, full = drop_record
    dt = opts.dt
    worst = {}
    for stride in (40, 100):  # 5 and 2 kHz
        fs = 1.0 / (dt * stride)
        for j in (1, stride // 2, stride - 1):
            rec, _ = _recorded(full, stride, 5 * stride + j)
            for interp in ("linear", "cubic"):
                out = lf.simulate_driven(soil, rec["Fb"], fs, DEVICE, keep=("zp", "ap"), onset=(5 * stride + j) * dt,
                                         interpolation=interp)
                e = max(np.max(np.abs(out[k] - rec[k])) / np.max(np.abs(full[k])) for k in ("zp", "ap"))
                worst[stride, interp] = max(worst.get((stride, interp), 0.0), e)
    for stride in (40, 100):
        assert worst[stride, "cubic"] < worst[stride, "linear"] / 20, worst
    assert worst[100, "cubic"] < 3e-3 and worst[40, "cubic"] < 2e-4, worst
    assert worst[100, "cubic"] / worst[40, "cubic"] > 8 > 2.5**2, worst  # 11.5; the lines' 7.3
    rec, _ = _recorded(full, 100, 550)
    F = jnp.asarray(rec["Fb"])
    f = lambda t: run_driven(DEVICE, soil, F, 2e3, 25, ("ap",), onset=t, interpolation="cubic")["ap"]  # noqa: E731
    t0, h = 550 * dt, 1e-7
    fd = (np.asarray(f(t0 + h)) - np.asarray(f(t0 - h))) / (2 * h)
    assert np.max(np.abs(np.asarray(jax.jacfwd(f)(t0)) - fd)) < 1e-5 * np.max(np.abs(fd))


def test_cubic_nodes_closed_form():
    """cubic_nodes against closed forms: a parabola is joined exactly (central and one-sided differences are
    exact for it); a parabola that falls through zero inside an interval, zero after it, keeps the parabola up
    to its root and is zero beyond; samples at or below the threshold are joined by lines."""
    from lfwd_jax.driven import cubic_nodes

    m, T = 8, 1e-3
    t_nodes = (np.arange(9)[:, None] + np.arange(m + 1)[None, :] / m) * T  # the nodes of intervals 0..8
    q = lambda t: 3000.0 + 4e5 * t - 7.5e7 * t**2  # noqa: E731 - its root, 9.531 ms, inside interval 9
    F = q(np.arange(10) * T)
    nodes = np.asarray(cubic_nodes(jnp.asarray(F), m, jnp.asarray(F > 0.0)))
    np.testing.assert_allclose(nodes, q(t_nodes), rtol=1e-12, atol=1e-9)
    root = (4e5 + np.sqrt(4e5**2 + 4 * 7.5e7 * 3000.0)) / (2 * 7.5e7)
    t = np.arange(14) * T
    F = np.maximum(q(t), 0.0)
    F[10] = 50.0  # noise below the threshold: the force rises linearly to it from the root
    nodes = np.asarray(cubic_nodes(jnp.asarray(F), m, jnp.asarray(F > 100.0)))
    th = np.arange(m + 1) / m
    th_u = root / T - 9
    assert 0 < th_u < 1
    np.testing.assert_allclose(nodes[9], np.where(th < th_u, q((9 + th) * T), 50.0 * (th - th_u) / (1 - th_u)),
                               rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(nodes[10], 50.0 * (1 - th), rtol=1e-14)
    assert np.all(nodes[11:] == 0.0)
    # the force linear between samples where they are not loaded (a threshold above sample 4)
    F = q(np.arange(10) * T)
    loaded = jnp.asarray(np.arange(10) != 4)
    nodes = np.asarray(cubic_nodes(jnp.asarray(F), m, loaded))
    th = np.arange(m + 1) / m
    for k in (3, 4):
        np.testing.assert_allclose(nodes[k], F[k] + (F[k + 1] - F[k]) * th, rtol=1e-14)
    with pytest.raises(lf.ParameterError, match="driven.interpolation"):
        lf.simulate_driven(lf.Cone(E_dyn=E_L), F, 1e3, interpolation="spline")
    with pytest.raises(lf.ParameterError, match="driven.load_threshold"):
        lf.simulate_driven(lf.Cone(E_dyn=E_L), F, 1e3, interpolation="cubic", load_threshold=float("nan"))


@pytest.mark.parametrize("name,tol", [("nearfield", 1e-9), ("sawtooth", 1e-5), ("sawtooth+nearfield", 1e-5)])
def test_static_limit(name, tol):
    """A slowly ramped, then constant force gives zp = F / K_l (in series with K_p with the near field).

    The ramp is the quintic smoothstep (F, F', F'' continuous at both ends), sampled at 1 kHz. The kinks of
    the piecewise-linear force still excite a vibration of ~1e-5 of zp; the saw-tooth keeps the last
    reversal above F / K_l (path dependence, eqs 5-7), so there the limit holds to ~1e-6 (tol 1e-5)."""
    soil = standard_soils()[name]
    fs = 1e3
    t = np.arange(400) / fs
    F0 = 5000.0
    x = np.minimum(t / 0.2, 1.0)
    F = F0 * x**3 * (10 - 15 * x + 6 * x**2)
    out = driven(soil, F, fs, substeps=5)
    p = ref_params(DEVICE, soil)
    flex = 1.0 / p["K_l"] + (1.0 / p["K_p"] if p["K_p"] is not None else 0.0)
    assert abs(out["zp"][-1] / (F0 * flex) - 1) < tol
    assert abs(out["Fs"][-1] / F0 - 1) < 1e-10
    assert abs(out["zn"][-1] / (F0 / p["K_l"]) - 1) < tol


def test_jacfwd_matches_finite_differences():
    """d/d(E_dyn_l, E_dyn_u, K_p) and the derivative along a force perturbation d (F + eps d, a skew of the
    pulse), from one jacfwd, against central differences."""
    F = jnp.asarray(half_sine())
    d = F * jnp.arange(N) / FS / T_PULSE
    sub = default_substeps(FS)
    idx = np.array([20, 45, 80, 150, 199])

    def f(theta):
        soil = lf.SawToothNearField(E_dyn_l=theta[0], E_dyn_u=theta[1], K_p=theta[2])
        out = run_driven(DEVICE, soil, F + theta[3] * d, FS, sub, ALL)
        return jnp.concatenate([out["zp"][idx], out["vp"][idx], jnp.max(out["zp"])[None]])

    theta = jnp.array([E_L, E_U, K_P, 0.0])
    J = np.asarray(jax.jacfwd(f)(theta))
    for i, h in enumerate((1e-5 * E_L, 1e-5 * E_U, 1e-5 * K_P, 1e-5)):
        e = jnp.zeros(4).at[i].set(h)
        fd = (np.asarray(f(theta + e)) - np.asarray(f(theta - e))) / (2 * h)
        scale = np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)))
        assert np.max(np.abs(J[:, i] - fd) / scale) < 1e-5, (i, J[:, i], fd)


def test_vmap_over_soils_and_forces():
    F = half_sine()
    sub = default_substeps(FS)
    E = jnp.array([5e7, 8e7, 1.2e8])

    def peak(E_l, scale):
        soil = lf.SawTooth(E_dyn_l=E_l, E_dyn_u=2 * E_l)
        return jnp.max(run_driven(DEVICE, soil, scale * jnp.asarray(F), FS, sub, ("zp",))["zp"])

    peaks = np.asarray(jax.vmap(peak)(E, jnp.array([1.0, 1.0, 0.5])))
    for Ei, sc, pk in zip(np.asarray(E), (1.0, 1.0, 0.5), peaks):
        one = driven(lf.SawTooth(E_dyn_l=float(Ei), E_dyn_u=2 * float(Ei)), sc * F, FS)
        assert abs(pk / np.max(one["zp"]) - 1) < 1e-12


def test_validation():
    soil = lf.Cone(E_dyn=E_L)
    F = half_sine()
    cases = [
        (dict(force=np.ones((2, 3))), "driven.force"),
        (dict(force=[1.0]), "driven.force"),
        (dict(force=np.array([0.0, np.nan, 1.0])), "driven.force"),
        (dict(force="abc"), "driven.force"),
        (dict(force=np.array([0.0, 1j, 1.0])), "driven.force"),  # not silently its real part
        (dict(fs=-1.0), "driven.fs"),
        (dict(fs=0.1), "driven.fs"),  # its default substeps (500000) were reported as driven.substeps
        (dict(fs=float("inf")), "driven.fs"),
        (dict(substeps=0), "driven.substeps"),
        (dict(fs=50.0, substeps=1), "driven.substeps"),  # 20 ms steps: coarser than the soil's period / 20
        (dict(soil=lf.Rigid()), "soil"),
        (dict(device="standard"), "device"),
        (dict(keep=("zp", "Fb")), "keep"),
    ]
    for kw, field in cases:
        args = dict(soil=soil, force=F, fs=FS, device=DEVICE, substeps=None, keep=("zp",))
        args.update(kw)
        with pytest.raises(lf.ParameterError) as err:
            lf.simulate_driven(**args)
        assert err.value.field == field, (kw, err.value)
    assert set(DRIVEN_SERIES) == set(ALL)
