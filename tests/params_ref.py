"""The reference solver's parameters of a device and soil (tests/reference.py), for the tests and for the
scripts in benchmarks/. No side effects: tests/conftest.py sets the suite's XLA flags at import, which a
benchmark must not inherit (it would time programs compiled at LLVM level 0)."""
from __future__ import annotations

import lfwd_jax as lf

G = 9.81


def system_of(device, soil):
    """(SoilCoefficients, System) of a device and soil."""
    co = soil.coefficients(device.plate_radius)
    return co, lf.assemble(device, co)


def ref_params(device, soil) -> dict:
    """The parameter dict of tests/reference.py for a device and soil model."""
    co, s = system_of(device, soil)
    f = float
    return dict(
        m=f(s.m), M=f(s.M), k=f(s.k), c=f(s.c), z0pre=f(s.z0pre), v1=f(s.v1), g=G,
        K_l=f(s.K_l), K_u=f(s.K_u), C_l=f(s.C_l), C_u=f(s.C_u),
        K_p=f(s.K_p) if co.nearfield else None, rigid=bool(co.rigid),
    )
