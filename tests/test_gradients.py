"""Gradients through the scan against central finite differences of the event-located reference solution.

For every parameter a fit may touch (soil moduli, K_p, nu, rho and every device field), d loss / d theta
from ``jax.jacfwd`` of the scan at the default dt must match central differences of the same loss computed
from tests/reference.py (an independent, exact-between-events solver). Cases include a force jump at the
switch (precompression stop, eq 17; re-contact), where masking without location would be biased.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lfwd_jax as lf
from conftest import ref_params as _ref_params
from reference import reference_solution

DEVICE_FIELDS = ("drop_mass", "guide_rod_mass", "plate_mass", "plate_radius", "drop_height", "buffer_stiffness", "buffer_damping")


def _build(theta, names, base_dev, soil_cls, base_soil):
    dev = dict(base_dev)
    soil = dict(base_soil)
    for n, v in zip(names, theta):
        (dev if n in dev else soil)[n] = v
    return lf.Device(**dev), soil_cls(**soil)


def _weights(n, seed=0):
    return np.random.default_rng(seed).normal(size=n)


CASES = {
    # name: (soil class, soil params, device overrides, options, catch)
    "sawtooth+nearfield": (lf.SawToothNearField, dict(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7, poisson=0.3, density=2000.0), {},
                           lf.Options(dt=1e-5, duration=0.03)),
    "cone, precompressed (stop, eq 17)": (lf.Cone, dict(E_dyn=6e7, poisson=0.25, density=1900.0), dict(buffer_precompression=2e-3),
                                          lf.Options(dt=1e-5, duration=0.03)),
    "sawtooth, cohesive nu": (lf.SawTooth, dict(E_dyn_l=5e7, E_dyn_u=1.2e8, poisson=0.4, density=2100.0), {},
                              lf.Options(dt=1e-5, duration=0.03)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_gradient_matches_reference_fd(case):
    soil_cls, soil_p, dev_over, opt = CASES[case]
    base_dev = {n: float(getattr(lf.Device(), n)) for n in DEVICE_FIELDS + ("buffer_precompression",)}
    base_dev.update(dev_over)
    names = [k for k in soil_p if k != "damping"] + list(DEVICE_FIELDS)
    if dev_over.get("buffer_precompression", 0) > 0:
        names.append("buffer_precompression")
    theta0 = np.array([soil_p.get(n, base_dev.get(n)) for n in names], float)
    n = opt.n_steps + 1
    w = _weights(n)
    t = np.arange(n) * opt.dt

    def loss_scan(log_theta):
        dev, soil = _build(jnp.exp(log_theta), names, base_dev, soil_cls, soil_p)
        series, ev = lf.run(dev, soil, opt, keep=("ap", "zp", "Fb"))
        ap, zp, Fb = series["ap"][0], series["zp"][0], series["Fb"][0]
        # a fit-like waveform functional plus the figures a fit or a study reads
        return jnp.stack([jnp.sum(w * ap) / n, jnp.sum(ap**2) / n, 1e3 * jnp.sum(w * zp) / n, jnp.sum(w * Fb) / n / 1e3])

    def loss_ref(log_theta):
        dev, soil = _build(np.exp(log_theta), names, base_dev, soil_cls, soil_p)
        r = reference_solution(_ref_params(dev, soil), t)
        ap, zp, Fb = r["ap"], r["zp"], r["Fb"]
        return np.array([np.sum(w * ap) / n, np.sum(ap**2) / n, 1e3 * np.sum(w * zp) / n, np.sum(w * Fb) / n / 1e3])

    x0 = np.log(theta0)
    J = np.asarray(jax.jit(jax.jacfwd(loss_scan))(jnp.asarray(x0)))
    h = 1e-5
    J_fd = np.zeros_like(J)
    for i in range(len(x0)):
        e = np.zeros_like(x0)
        e[i] = h
        J_fd[:, i] = (loss_ref(x0 + e) - loss_ref(x0 - e)) / (2 * h)
    scale = np.max(np.abs(J_fd), axis=1, keepdims=True)
    err = np.abs(J - J_fd) / scale
    worst = np.unravel_index(np.argmax(err), err.shape)
    print(f"{case}: max relative gradient error {err.max():.2e} ({names[worst[1]]})")
    assert np.all(np.isfinite(J))
    assert err.max() < 2e-3, f"{case}: worst gradient error {err.max():.2e} at output {worst[0]}, parameter {names[worst[1]]}"


def test_gradient_of_evaluation_figures():
    """d s_max, d Fb_max and d contact duration: jacfwd against central differences of the reference."""
    opt = lf.Options(dt=1e-5, duration=0.03)
    names = ["E_dyn_l", "E_dyn_u", "K_p", "drop_height", "buffer_damping"]
    soil_p = dict(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7)
    base_dev = {n: float(getattr(lf.Device(), n)) for n in DEVICE_FIELDS + ("buffer_precompression",)}
    t = np.arange(opt.n_steps + 1) * opt.dt

    def f_scan(x):
        dev, soil = _build(jnp.exp(x), names, base_dev, lf.SawToothNearField, soil_p)
        _, ev = lf.run(dev, soil, opt, keep=("zp",))
        return jnp.stack([ev["s_max_mm"][0], ev["buffer_force_max_N"][0] / 1e3, ev["contact_duration_s"][0] * 1e3])

    def f_ref(x):
        dev, soil = _build(np.exp(x), names, base_dev, lf.SawToothNearField, soil_p)
        r = reference_solution(_ref_params(dev, soil), t)
        return np.array([r["s_max"] * 1e3, r["Fb_max"] / 1e3, r["t_first_uplift"] * 1e3])

    x0 = np.log([soil_p.get(n, base_dev.get(n)) for n in names])
    J = np.asarray(jax.jacfwd(f_scan)(jnp.asarray(x0)))
    J_fd = np.stack([(f_ref(x0 + h) - f_ref(x0 - h)) / 2e-5 for h in np.eye(len(x0)) * 1e-5], axis=1)
    err = np.abs(J - J_fd) / np.max(np.abs(J_fd), axis=1, keepdims=True)
    assert err.max() < 1e-3, err


def test_reverse_mode_equals_forward_mode():
    opt = lf.Options(dt=2e-5, duration=0.02)

    def f(E):
        _, ev = lf.run(lf.Device(), lf.SawToothNearField(E_dyn_l=E, E_dyn_u=2 * E, K_p=E), opt, keep=("zp",))
        return ev["s_max_mm"][0]

    g_rev = float(jax.jit(jax.grad(f))(8e7))
    g_fwd = float(jax.jit(jax.jacfwd(f))(8e7))
    assert np.isfinite(g_rev) and g_rev < 0
    assert abs(g_rev - g_fwd) <= 1e-9 * abs(g_fwd)
