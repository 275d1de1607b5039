"""Smooth switching: converges to masked switching as the width goes to 0, and is differentiable."""
import jax
import numpy as np
import pytest

import lfwd_jax as lf

SOIL = lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7)
KEYS = ("s_max_mm", "buffer_force_max_N", "contact_duration_s", "permanent_set_mm")


@pytest.fixture(scope="module")
def masked():
    return lf.simulate(SOIL, duration=0.03)


def test_smooth_tends_to_masked(masked):
    errs = []
    for width in (1e-4, 2e-5, 5e-6):
        res = lf.simulate(SOIL, duration=0.03, switching="smooth", smooth_width=width)
        e = max(abs(res.evaluation[k][0] - masked.evaluation[k][0]) / abs(masked.evaluation[k][0]) for k in KEYS)
        errs.append(e)
    assert errs[0] < 5e-3
    assert errs[2] < 1e-4
    assert errs[0] > errs[1] > errs[2]


def test_weight_is_continuous_and_bounded():
    width = 1e-4
    res = lf.simulate(SOIL, duration=0.03, switching="smooth", smooth_width=width)
    w = res.series["weight"][0]
    assert np.all((w >= 0) & (w <= 1))
    assert w[0] == 1.0 and w[-1] < 1e-6
    # a logistic of width W changes by at most dt / (4 W) per step
    assert np.max(np.abs(np.diff(w))) <= 1.05 * res.options.dt / (4 * width)


def test_smooth_gradient_matches_its_own_finite_differences():
    opt = lf.Options(duration=0.03, switching="smooth", smooth_width=5e-5)

    def f(E):
        _, ev = lf.run(lf.Device(), lf.SawToothNearField(E_dyn_l=E, E_dyn_u=2 * E, K_p=E), opt, keep=("zp",))
        return ev["permanent_set_mm"][0]

    g = float(jax.jacfwd(f)(8e7))
    h = 8e7 * 1e-5
    fd = (float(f(8e7 + h)) - float(f(8e7 - h))) / (2 * h)
    assert np.isfinite(g)
    assert abs(g - fd) <= 1e-4 * abs(fd)
