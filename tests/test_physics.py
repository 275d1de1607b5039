"""Physics checks against independent knowledge: statics (eqs A3, A10), the closed-form damped SDOF on rigid
ground, the energy balance of a drop, force continuity at saw-tooth reversals (eq 5) and drop sequences.

Nothing here compares the simulator with earlier output of itself: every expected value is derived from the
equations of motion (MODEL_NOTES, system.py docstring) by hand.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

import lfwd_jax as lf
from conftest import E_L, E_U, G, K_P, OPT, hermite, integral_of_square, simulate, system_of

# ------------------------------------------------------------------------------------------------------
# 1. statics: a weight put gently on the buffer settles at the static solution

#: Tiny drop height, strongly damped buffer (c does not enter the static solution): settles in ~0.1 s.
STATIC_DEVICE = lf.Device(drop_height=1e-9, buffer_damping=2000.0)
STATIC_OPT = lf.Options(dt=1e-4, duration=0.5)


@pytest.mark.parametrize("soil", [lf.Cone(E_dyn=E_L), lf.NearField(E_dyn=E_L, K_p=K_P)], ids=["cone", "nearfield"])
def test_static_solution(soil):
    res = simulate(soil, STATIC_DEVICE, STATIC_OPT)
    co, s = system_of(STATIC_DEVICE, soil)
    m, k, K = float(s.m), float(s.k), float(s.K_l)
    S = {key: v[0] for key, v in res.series.items()}
    assert res.evaluation["n_uplifts"][0] == 0, "the gently placed weight must stay on the buffer"
    assert np.all(S["contact"] == 1)
    if co.nearfield:
        Kp = float(s.K_p)
        zp_static = m * G * (K + Kp) / (K * Kp)  # eq (A10): cone and near-field spring in series
        zn_static = m * G / K
        np.testing.assert_allclose(S["zn"][-1], zn_static, rtol=1e-6)
    else:
        zp_static = m * G / K  # eq (A3)
    z0_static = m * G / k + zp_static
    np.testing.assert_allclose(S["zp"][-1], zp_static, rtol=1e-6)
    np.testing.assert_allclose(S["z0"][-1], z0_static, rtol=1e-6)
    np.testing.assert_allclose(S["Fb"][-1], m * G, rtol=1e-6)  # the buffer carries the weight
    np.testing.assert_allclose(S["Fs"][-1], m * G, rtol=1e-6)  # ... and passes it to the soil
    assert abs(S["v0"][-1]) < 1e-9 and abs(S["vp"][-1]) < 1e-9


# ------------------------------------------------------------------------------------------------------
# 2. rigid ground: m x'' + c x' + k x = m g, x(0) = z0pre, x'(0) = v1 (x = weight displacement = buffer
#    compression), Fb = k x + c x'; contact ends at Fb = 0 or at the stop x = z0pre, whichever comes first.


class DampedSDOF:
    """Closed form of the weight on the buffer over rigid ground (underdamped)."""

    def __init__(self, m, k, c, x0, v1, g=G):
        self.m, self.k, self.c = m, k, c
        w = math.sqrt(k / m)
        zeta = c / (2.0 * math.sqrt(k * m))
        assert zeta < 1
        self.sig = zeta * w
        self.wd = w * math.sqrt(1.0 - zeta**2)
        self.xs = m * g / k
        self.a = x0 - self.xs
        self.b = (v1 + self.sig * self.a) / self.wd
        self.g = g

    def x(self, t):
        return self.xs + np.exp(-self.sig * t) * (self.a * np.cos(self.wd * t) + self.b * np.sin(self.wd * t))

    def v(self, t):
        e = np.exp(-self.sig * t)
        return e * ((-self.sig * self.a + self.wd * self.b) * np.cos(self.wd * t)
                    + (-self.sig * self.b - self.wd * self.a) * np.sin(self.wd * t))

    def acc(self, t):
        return self.g - (self.k * self.x(t) + self.c * self.v(t)) / self.m

    def force(self, t):
        return self.k * self.x(t) + self.c * self.v(t)

    def force_rate(self, t):
        return self.k * self.v(t) + self.c * self.acc(t)

    def first_root(self, f, t_end, n=200001):
        tt = np.linspace(0.0, t_end, n)
        fv = f(tt)
        i = int(np.flatnonzero((fv[:-1] > 0) & (fv[1:] <= 0))[0])
        return brentq(f, tt[i], tt[i + 1], xtol=1e-17, rtol=8.9e-16)


@pytest.mark.parametrize("z0pre", [0.0, 2e-3], ids=["no-precompression", "precompression-2mm"])
def test_rigid_ground_closed_form(z0pre):
    dev = lf.Device(buffer_precompression=z0pre)
    res = simulate(lf.Rigid(), dev, OPT)
    m, k, c = dev.drop_mass, dev.buffer_stiffness, dev.buffer_damping
    v1 = math.sqrt(2 * G * dev.drop_height)
    sd = DampedSDOF(m, k, c, z0pre, v1)
    period = 2 * math.pi / sd.wd
    t_force = sd.first_root(sd.force, period)
    if z0pre > 0:
        t_stop = sd.first_root(lambda t: sd.x(t) - z0pre, period)
        assert t_stop < t_force  # for this device the spring reaches its stop while still pushing
        assert sd.force(t_stop) > 0.05 * sd.force(0.5 * t_stop)
        t_end, code = t_stop, 2
    else:
        t_end, code = t_force, 1
    t_peak = sd.first_root(sd.force_rate, t_end)
    F_peak = sd.force(t_peak)

    S = {key: v[0] for key, v in res.series.items()}
    t = np.arange(S["Fb"].size) * OPT.dt
    ev = res.evaluation
    # the pulse: every sample in contact matches the closed form
    inside = t < t_end - 1e-9  # (the calibrated pulse ends within 1e-13 s of a grid point)
    assert np.all(S["contact"][inside] == 1) and np.all(S["contact"][t > t_end + OPT.dt] == 0)
    np.testing.assert_allclose(S["Fb"][inside], sd.force(t[inside]), rtol=0, atol=1e-6 * F_peak)
    np.testing.assert_allclose(S["z0"][inside], sd.x(t[inside]), rtol=0, atol=1e-6 * np.max(sd.x(t[inside])))
    np.testing.assert_allclose(S["v0"][inside], sd.v(t[inside]), rtol=0, atol=1e-6 * v1)
    assert S["Fb"][0] == pytest.approx(k * z0pre + c * v1, rel=1e-12)  # force at touch (MODEL_NOTES item 4)
    assert np.all(S["Fb"][t > t_end + OPT.dt] == 0)
    assert np.all(S["zp"] == 0) and np.all(S["vp"] == 0)
    np.testing.assert_allclose(S["Fs"], S["Fb"], rtol=0, atol=0)  # rigid: the ground takes the buffer force
    # evaluation
    assert ev["buffer_force_max_N"][0] == pytest.approx(F_peak, rel=1e-6)
    assert ev["contact_duration_s"][0] == pytest.approx(t_end, rel=1e-6)
    assert ev["n_uplifts"][0] == 1
    # the event that ends the pulse, in the step containing t_end
    n_ev = np.flatnonzero(S["event"])
    assert len(n_ev) == 1 and int(S["event"][n_ev[0]]) == code
    assert (n_ev[0] - 1) * OPT.dt - 1e-9 <= t_end <= n_ev[0] * OPT.dt + 1e-9
    # after the pulse the weight flies up freely: v0(t) = v0(t_end) + g (t - t_end)
    after = t > t_end + OPT.dt
    v_sep = sd.v(t_end)
    np.testing.assert_allclose(S["v0"][after], v_sep + G * (t[after] - t_end), rtol=0, atol=1e-6 * v1)


def test_standard_device_calibration_figures():
    """The calibrated standard device reproduces the calibration record it was fitted to (MODEL_NOTES:
    mean peak about 7.08 kN and pulse about 16.1 ms on rigid ground), and the 0.1 MN/m^2 of the standard."""
    res = simulate(lf.Rigid(), lf.Device(), OPT)
    F = res.evaluation["buffer_force_max_N"][0]
    T = res.evaluation["contact_duration_s"][0]
    assert 7072 * 0.995 <= F <= 7091 * 1.005
    assert 16.08e-3 * 0.995 <= T <= 16.14e-3 * 1.005
    assert F / (math.pi * 0.15**2) == pytest.approx(0.1e6, rel=0.01)


# ------------------------------------------------------------------------------------------------------
# 3. energy balance over a drop (linear soils, masked switching)


def _energy_terms(res, device, soil):
    """(E0, dissipated, E_end) from the series of one drop, all from the physics:

    E = 1/2 m v0^2 - m g z0 + 1/2 k delta^2 + 1/2 M vp^2 + 1/2 K (zn - zpl)^2 + 1/2 K_p (zp - zn)^2
    (only the weight's gravity: the dead weight of the device is in the reference position), delta the buffer
    compression (z0 - zp in contact; in flight it relaxes, k delta + c delta' = 0, down to z0pre).
    Dissipation: c (v0 - vp)^2 in contact, C vn^2 in the cone dashpot, 1/2 k (delta_sep^2 - delta_end^2) of
    the relaxing buffer in flight.
    """
    co, s = system_of(device, soil)
    m, M, k, c, z0pre = (float(x) for x in (s.m, s.M, s.k, s.c, s.z0pre))
    dt = res.options.dt
    S = {key: v[0] for key, v in res.series.items()}
    T = (S["z0"].size - 1) * dt
    t_sep = float(res.evaluation["contact_duration_s"][0])
    n = int(np.floor(t_sep / dt))
    assert S["contact"][n] == 1 and S["contact"][n + 1] == 0 and res.evaluation["n_uplifts"][0] == 1
    assert np.all(S["contact"][: n + 1] == 1) and np.all(S["contact"][n + 1 :] == 0)
    tau = t_sep - n * dt
    rel_v = S["v0"] - S["vp"]
    rel_a = S["a0"] - S["ap"]

    # buffer dashpot, contact only: full steps, then the part of step n before the uplift
    D_buffer = c * integral_of_square(rel_v[: n + 1], rel_a[: n + 1], dt).sum()
    D_buffer += c * integral_of_square(rel_v[n : n + 2], rel_a[n : n + 2], dt, theta_end=tau / dt).sum()

    if co.rigid:
        D_cone, E_soil_end = 0.0, 0.0
        jerk = -S["dFb"][n] / m
    elif co.nearfield:
        K, C, Kp = float(s.K_l), float(s.C_l), float(s.K_p)
        an = (Kp * (S["vp"] - S["vn"]) - K * S["vn"]) / C  # rate of the massless node's velocity
        D_cone = C * integral_of_square(S["vn"], an, dt).sum()
        E_soil_end = 0.5 * K * (S["zn"][-1] - S["zpl"][-1]) ** 2 + 0.5 * Kp * (S["zp"][-1] - S["zn"][-1]) ** 2
        jerk = -S["dFb"][n] * (1 / m + 1 / M) + Kp * (S["vp"][n] - S["vn"][n]) / M
    else:
        K, C = float(s.K_l), float(s.C_l)
        D_cone = C * integral_of_square(S["vp"], S["ap"], dt).sum()
        E_soil_end = 0.5 * K * (S["zp"][-1] - S["zpl"][-1]) ** 2
        jerk = -S["dFb"][n] * (1 / m + 1 / M) + (K * S["vp"][n] + C * S["ap"][n]) / M

    code = int(S["event"][n + 1])
    if code == 2:  # stop: the spring stays at its precompressed length
        d_sep = z0pre
    else:  # zero force: the compression at t_sep, Taylor from the last contact sample
        assert code == 1
        d_sep = (S["z0"][n] - S["zp"][n]) + rel_v[n] * tau + 0.5 * rel_a[n] * tau**2 + jerk * tau**3 / 6
    d_end = max(z0pre, d_sep * math.exp(-k * (T - t_sep) / c))
    D_relax = 0.5 * k * (d_sep**2 - d_end**2)

    v1 = float(s.v1)
    E0 = 0.5 * m * v1**2 - m * G * z0pre + 0.5 * k * z0pre**2
    E_end = 0.5 * m * S["v0"][-1] ** 2 - m * G * S["z0"][-1] + 0.5 * k * d_end**2 + 0.5 * M * S["vp"][-1] ** 2 + E_soil_end
    return E0, D_buffer + D_cone + D_relax, E_end, dict(buffer=D_buffer, cone=D_cone, relax=D_relax)


ENERGY_CASES = {
    "cone": (lf.Cone(E_dyn=E_L), lf.Device()),
    "nearfield": (lf.NearField(E_dyn=E_L, K_p=K_P), lf.Device()),
    "lumped": (lf.Lumped(K=2.0e7, C=3.0e4, dM=5.0), lf.Device()),
    "rigid": (lf.Rigid(), lf.Device()),
    "cone-precompressed": (lf.Cone(E_dyn=E_L), lf.Device(buffer_precompression=2e-3)),
}


@pytest.mark.parametrize("case", list(ENERGY_CASES))
def test_energy_balance(case):
    soil, dev = ENERGY_CASES[case]
    res = simulate(soil, dev, OPT)
    E0, D, E_end, parts = _energy_terms(res, dev, soil)
    assert all(v >= 0 for v in parts.values()), parts
    assert D > 0.01 * E0  # the check is not vacuous: a sizeable part of the energy is dissipated
    residual = (E0 - D - E_end) / E0
    assert abs(residual) < 1e-6, f"energy residual {residual:.3e} (E0 {E0:.6f} J, dissipated {parts}, E_end {E_end:.6f} J)"


# ------------------------------------------------------------------------------------------------------
# 4. force continuity at every saw-tooth reversal (eq 5)

SAWTOOTH_SOILS = {
    "sawtooth": lf.SawTooth(E_dyn_l=E_L, E_dyn_u=E_U),
    "sawtooth+nearfield": lf.SawToothNearField(E_dyn_l=E_L, E_dyn_u=E_U, K_p=K_P),
}


@pytest.mark.parametrize("name", list(SAWTOOTH_SOILS))
def test_force_continuity_at_reversals(name):
    soil = SAWTOOTH_SOILS[name]
    dev = lf.Device()
    res = simulate(soil, dev, OPT)
    co, s = system_of(dev, soil)
    Kb = (float(s.K_l), float(s.K_u))
    dt = OPT.dt
    S = {key: v[0] for key, v in res.series.items()}
    F_peak = float(np.max(np.abs(S["Fs"])))
    rev = np.flatnonzero(S["event"] == 4)
    assert rev.size >= 3, "expected several reversals (loading, unloading, free vibration)"
    assert S["branch"][rev[0] - 1] == 0 and S["branch"][rev[0]] == 1  # first reversal: loading -> unloading
    th = np.linspace(0.0, 1.0, 2001)
    worst = 0.0
    for j in rev:
        b0, b1 = int(S["branch"][j - 1]), int(S["branch"][j])
        assert b1 == 1 - b0, f"reversal at sample {j} does not switch the branch"
        # node position at the reversal: extremum of the node's Hermite interpolant in the step
        zn_h = hermite(th, S["zn"][j - 1], S["vn"][j - 1] * dt, S["zn"][j], S["vn"][j] * dt)
        z_y = zn_h.max() if b0 == 0 else zn_h.min()
        F_before = Kb[b0] * (z_y - S["zpl"][j - 1])
        F_after = Kb[b1] * (z_y - S["zpl"][j])
        worst = max(worst, abs(F_after - F_before))
    assert worst < 1e-6 * F_peak, f"cone spring force jumps by {worst:.3e} N at a reversal (peak {F_peak:.1f} N)"

    # the soil force itself: the step across a reversal changes Fs no more than its neighbours allow
    Fs = S["Fs"]
    for j in rev:
        if j < 2 or j + 1 >= Fs.size:
            continue
        d_prev, d_ev, d_next = Fs[j - 1] - Fs[j - 2], Fs[j] - Fs[j - 1], Fs[j + 1] - Fs[j]
        tol = 1e-6 * F_peak + abs(d_next - d_prev)
        assert min(d_prev, d_next) - tol <= d_ev <= max(d_prev, d_next) + tol, (
            f"soil force jumps at the reversal at t = {j * dt:.5f} s: steps {d_prev:.4g}, {d_ev:.4g}, {d_next:.4g} N"
        )


# ------------------------------------------------------------------------------------------------------
# 9. drop sequences

OPT6 = OPT.replace(drops=6)


def test_drop_sequence_sawtooth():
    """The linear saw-tooth is translation invariant: every drop of a sequence repeats the first one, shifted
    by the permanent set that accumulates (eqs 5-7)."""
    soil = lf.SawTooth(E_dyn_l=E_L, E_dyn_u=E_U)
    seq = simulate(soil, lf.Device(), OPT6).evaluation
    one = simulate(soil, lf.Device(), OPT).evaluation
    np.testing.assert_allclose(seq["s_max_mm"], one["s_max_mm"][0], rtol=1e-6)
    np.testing.assert_allclose(seq["buffer_force_max_N"], one["buffer_force_max_N"][0], rtol=1e-6)
    np.testing.assert_allclose(seq["contact_duration_s"], one["contact_duration_s"][0], rtol=1e-6)
    np.testing.assert_allclose(seq["permanent_set_mm"], one["permanent_set_mm"][0], rtol=1e-6)
    # the set is a sizeable fraction of the settlement: the first unloading alone leaves (1 - K_l/K_u) s_max
    ratio = float(soil.coefficients(0.15).K_l / soil.coefficients(0.15).K_u)
    assert np.all(seq["permanent_set_mm"] > 0.5 * (1 - ratio) * seq["s_max_mm"])


def test_drop_sequence_cone_has_no_permanent_set():
    seq = simulate(lf.Cone(E_dyn=E_L), lf.Device(), OPT6)
    assert np.all(np.abs(seq.evaluation["permanent_set_mm"]) < 1e-12)
    assert np.all(np.abs(seq.series["zpl"]) < 1e-15)
    np.testing.assert_allclose(seq.evaluation["s_max_mm"], seq.evaluation["s_max_mm"][0], rtol=1e-9)


@pytest.mark.parametrize("soil", [lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7),
                                  lf.SawTooth(E_dyn_l=5e7, E_dyn_u=1.2e8, poisson=0.4), lf.Cone(E_dyn=1e8),
                                  lf.Lumped(K=3e7, C=1e5), lf.Rigid()], ids=lambda s: type(s).__name__)
def test_mode_matrices_are_the_jacobians_of_the_vector_field(soil):
    """The mode matrices are read off column by column (system.linear_matrix): inside jit, where the
    simulations build them, they equal the Jacobian of the same field bit for bit (the field is linear), for
    every mode and for the load-driven mode; and gradients pass through them."""
    import jax
    import jax.numpy as jnp

    from lfwd_jax.solver import _modes
    from lfwd_jax.system import N_AUG, N_DRIVEN, driven_mode_field, driven_mode_matrix, mode_field, mode_matrix

    device = lf.Device(buffer_precompression=0.002)
    s = lf.assemble(device, soil.coefficients(device.plate_radius))
    for c, b in _modes():
        jac = jax.jit(lambda s: jax.jacfwd(lambda y: jnp.stack(mode_field(s, c, b)(y)))(jnp.zeros(N_AUG)))(s)
        np.testing.assert_array_equal(np.asarray(jax.jit(lambda s: mode_matrix(s, c, b))(s)), np.asarray(jac))
    for b in (0.0, 1.0):
        jac = jax.jit(lambda s: jax.jacfwd(lambda y: jnp.stack(driven_mode_field(s, b)(y)))(jnp.zeros(N_DRIVEN)))(s)
        np.testing.assert_array_equal(np.asarray(jax.jit(lambda s: driven_mode_matrix(s, b))(s)), np.asarray(jac))
    k = float(s.k)
    grad = jax.grad(lambda m: mode_matrix(lf.assemble(lf.Device(drop_mass=m), soil.coefficients(0.15)), 1.0, 0.0)[1, 0])
    assert float(grad(10.0)) == pytest.approx(k / 100.0, rel=1e-12)  # d(-k/m)/dm = k/m^2
