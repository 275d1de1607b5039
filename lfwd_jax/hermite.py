"""Cubic Hermite interpolation inside one step, from values and rates at both ends.

Used to locate switches inside a step (roots), to refine peaks between samples (maxima) and to integrate
a force over part of a step (moments). theta in [0, 1] is the fraction of the step; slopes are per unit
theta (rate times dt).
"""
import jax
import jax.numpy as jnp


def hermite_poly(th, s0, d0, s1, d1):
    """Cubic Hermite interpolant p(theta) on [0, 1] and its first derivative (slopes d0, d1 per unit theta)."""
    t2 = th * th
    t3 = t2 * th
    p = (2 * t3 - 3 * t2 + 1) * s0 + (t3 - 2 * t2 + th) * d0 + (3 * t2 - 2 * t3) * s1 + (t3 - t2) * d1
    dp = (6 * t2 - 6 * th) * (s0 - s1) + (3 * t2 - 4 * th + 1) * d0 + (3 * t2 - 2 * th) * d1
    return p, dp


def hermite_curvature(th, s0, d0, s1, d1):
    """Second derivative of the cubic Hermite interpolant with respect to theta."""
    return (12 * th - 6) * (s0 - s1) + (6 * th - 4) * d0 + (6 * th - 2) * d1


def hermite_root(s0, d0, s1, d1, iterations: int = 2):
    """Root theta in [0, 1] of the cubic Hermite interpolant with s(0) = s0 > 0 > s1 = s(1), slopes d0, d1
    (per unit theta).

    A safeguarded Newton iteration (bisection fallback) from the secant estimate finds the root without
    gradients; one last Newton step carries them, which is the implicit-function derivative
    d theta = -dp / p'(theta) (exact at the root, whatever path the safeguarded iteration took).
    """
    sg = jax.lax.stop_gradient
    a0, b0, a1, b1 = sg(s0), sg(d0), sg(s1), sg(d1)
    th = jnp.clip(a0 / (a0 - a1), 0.0, 1.0)
    lo, hi = jnp.zeros_like(th), jnp.ones_like(th)
    for _ in range(iterations):
        p, dp = hermite_poly(th, a0, b0, a1, b1)
        lo = jnp.where(p > 0, th, lo)
        hi = jnp.where(p > 0, hi, th)
        newton = th - p / jnp.where(dp < 0, dp, -1.0)
        ok = (dp < 0) & (newton >= lo) & (newton <= hi)
        th = jnp.where(ok, newton, 0.5 * (lo + hi))
    p, dp = hermite_poly(th, s0, d0, s1, d1)
    step = p / jnp.where(sg(dp) < 0, dp, -1.0)
    return jnp.clip(th - jnp.where(sg(dp) < 0, step, 0.0), 0.0, 1.0)


def hermite_value(theta, s0, d0, s1, d1):
    """Cubic Hermite interpolant at theta (slopes per unit theta)."""
    return hermite_poly(theta, s0, d0, s1, d1)[0]


def hermite_tail_moments(theta, s0, d0, s1, d1):
    """Integrals over [theta, 1] of the Hermite cubic p: (int p, int p (1 - tau)), in units of the step."""

    def prim(t):  # antiderivatives of p and of p (1 - t), basis by basis
        t2, t3, t4, t5 = t * t, t**3, t**4, t**5
        P = [t4 / 2 - t3 + t, t4 / 4 - 2 * t3 / 3 + t2 / 2, t3 - t4 / 2, t4 / 4 - t3 / 3]
        # int h(t)(1 - t) = int h - int t h
        Q = [
            P[0] - (2 * t5 / 5 - 3 * t4 / 4 + t2 / 2),
            P[1] - (t5 / 5 - t4 / 2 + t3 / 3),
            P[2] - (3 * t4 / 4 - 2 * t5 / 5),
            P[3] - (t5 / 5 - t4 / 4),
        ]
        return P, Q

    P1, Q1 = prim(1.0)
    Pt, Qt = prim(theta)
    coeffs = (s0, d0, s1, d1)
    i1 = sum(cf * (a - b) for cf, a, b in zip(coeffs, P1, Pt))
    i2 = sum(cf * (a - b) for cf, a, b in zip(coeffs, Q1, Qt))
    return i1, i2
