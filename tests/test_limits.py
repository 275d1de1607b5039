"""Limits and special cases of the soil models: K_p -> infinity, E_dyn_u = E_dyn_l, nu = 1/3, the printed
eq (2), and the cone coefficients against Wolf's formulas written independently (G, c_p, c_s)."""
from __future__ import annotations

import math

import numpy as np
import pytest

import lfwd_jax as lf
from conftest import E_L, K_P, OPT, rel, simulate

R = 0.15
RHO = 2000.0


def test_nearfield_tends_to_cone_as_Kp_grows(device):
    cone = simulate(lf.Cone(E_dyn=E_L), device)
    K = float(lf.Cone(E_dyn=E_L).coefficients(R).K_l)
    errors = []
    for factor in (1e2, 1e3, 1e4):
        soil = lf.NearField(E_dyn=E_L, K_p=factor * K)
        lf.check_inputs(device, soil, OPT)  # the stiff node is still resolved at the default dt
        nf = simulate(soil, device)
        errors.append(rel(nf.evaluation["s_max_mm"][0], cone.evaluation["s_max_mm"][0]))
        # the near field only adds compliance: it settles more than the cone alone
        assert nf.evaluation["s_max_mm"][0] > cone.evaluation["s_max_mm"][0]
    assert errors[-1] <= 1e-3, errors
    # first order in 1/K_p: each decade of K_p shrinks the difference about tenfold (static: K/K_p)
    for a, b in zip(errors[:-1], errors[1:]):
        assert 5.0 < a / b < 20.0, errors
    assert errors[-1] == pytest.approx(1e-4, rel=0.5)  # ~ K / K_p


def test_equal_moduli_sawtooth_is_cone(device):
    a = simulate(lf.Cone(E_dyn=E_L), device)
    b = simulate(lf.SawTooth(E_dyn_l=E_L, E_dyn_u=E_L), device)
    for key in ("z0", "zp", "vp", "ap", "Fb", "Fs", "zpl"):
        scale = max(np.max(np.abs(a.series[key])), 1e-300)
        assert np.max(np.abs(a.series[key] - b.series[key])) <= 1e-10 * scale, key
    for key, v in a.evaluation.items():
        np.testing.assert_allclose(b.evaluation[key], v, rtol=1e-10, atol=1e-300, err_msg=key)
    assert np.all(b.series["zpl"] == 0)


def test_equal_moduli_sawtooth_nearfield_is_nearfield(device):
    a = simulate(lf.NearField(E_dyn=E_L, K_p=K_P), device)
    b = simulate(lf.SawToothNearField(E_dyn_l=E_L, E_dyn_u=E_L, K_p=K_P), device)
    for key in ("z0", "zp", "zn", "vn", "ap", "Fb", "Fs", "zpl"):
        scale = max(np.max(np.abs(a.series[key])), 1e-300)
        assert np.max(np.abs(a.series[key] - b.series[key])) <= 1e-10 * scale, key
    for key, v in a.evaluation.items():
        np.testing.assert_allclose(b.evaluation[key], v, rtol=1e-10, atol=1e-300, err_msg=key)


def test_poisson_one_third_is_continuous(device):
    lo, mid, hi = 1 / 3 - 1e-9, 1 / 3, 1 / 3 + 1e-9
    co = {nu: lf.Cone(E_dyn=E_L, poisson=nu).coefficients(R) for nu in (lo, mid, hi)}
    for name in ("K_l", "C_l"):
        a, b = float(getattr(co[lo], name)), float(getattr(co[hi], name))
        assert rel(a, b) < 1e-7, f"{name} jumps at nu = 1/3: {a!r} vs {b!r}"
    assert float(co[lo].dM) == 0.0 and float(co[mid].dM) == 0.0 and 0.0 <= float(co[hi].dM) < 1e-6
    s = {nu: simulate(lf.Cone(E_dyn=E_L, poisson=nu), device).evaluation["s_max_mm"][0] for nu in (lo, hi)}
    assert rel(s[lo], s[hi]) < 1e-7


@pytest.mark.parametrize("nu", [0.0, 0.2, 0.3, 1 / 3, 0.4, 0.45])
def test_printed_eq2_damping(nu):
    wolf = lf.Cone(E_dyn=E_L, poisson=nu).coefficients(R)
    printed = lf.Cone(E_dyn=E_L, poisson=nu, damping="printed").coefficients(R)
    ratio = float(printed.C_l) / float(wolf.C_l)
    expected = math.sqrt(2.0) if nu <= 1 / 3 else 1.0  # eq (2) only applies for nu <= 1/3
    assert ratio == pytest.approx(expected, rel=1e-12)
    assert float(printed.K_l) == float(wolf.K_l) and float(printed.dM) == float(wolf.dM)


@pytest.mark.parametrize("nu", [0.0, 0.25, 0.3, 1 / 3, 0.4, 0.45])
def test_cone_coefficients_wolf(nu):
    """Wolf's vertical cone from the wave speeds: K = 4 G r / (1 - nu); C = rho c pi r^2 with c = c_p for
    nu <= 1/3 and c = 2 c_s above, where also dM = 2.4 pi (nu - 1/3) rho r^3 moves with the plate."""
    E = E_L  # constrained modulus rho c_p^2
    G_mod = E * (1 - 2 * nu) / (2 * (1 - nu))
    c_p, c_s = math.sqrt(E / RHO), math.sqrt(G_mod / RHO)
    co = lf.Cone(E_dyn=E, poisson=nu, density=RHO).coefficients(R)
    assert float(co.K_l) == pytest.approx(4 * G_mod * R / (1 - nu), rel=1e-12)
    c = c_p if nu <= 1 / 3 else 2 * c_s
    assert float(co.C_l) == pytest.approx(RHO * c * math.pi * R**2, rel=1e-12)
    dM = 2.4 * math.pi * (nu - 1 / 3) * RHO * R**3 if nu > 1 / 3 else 0.0
    assert float(co.dM) == pytest.approx(dM, rel=1e-12, abs=1e-300)
    dev = lf.Device()
    sysm = lf.assemble(dev, co)
    assert float(sysm.M) == pytest.approx(dev.guide_rod_mass + dev.plate_mass + dM, rel=1e-12)  # eq (9)
