"""Cubic Hermite interpolation inside one step, from values and rates at both ends.

Used to locate switches inside a step (roots), to refine peaks between samples (maxima) and to integrate
a force over part of a step (moments). theta in [0, 1] is the fraction of the step; slopes are per unit
theta (rate times dt).
"""
import jax
import jax.numpy as jnp
import numpy as np
from numpy.polynomial import polynomial as P


def _monomial(s0, d0, s1, d1):
    """The coefficients of theta^2 and theta^3 of the cubic Hermite interpolant p = s0 + d0 theta + c2 theta^2
    + c3 theta^3 (the expansion of the basis h00 ... h11 of :data:`_BASIS`)."""
    return 3.0 * (s1 - s0) - 2.0 * d0 - d1, 2.0 * (s0 - s1) + d0 + d1


def hermite_poly(th, s0, d0, s1, d1):
    """Cubic Hermite interpolant p(theta) on [0, 1] and its first derivative (slopes d0, d1 per unit theta).

    Evaluated by Horner's rule in theta: a root or a maximum is sought with several evaluations at the same
    end values, which then share c2 and c3 (XLA computes them once). A third of the operations of the sums
    over the Hermite basis, which were about a fifth of the full step of a Monte Carlo event group."""
    c2, c3 = _monomial(s0, d0, s1, d1)
    p = s0 + th * (d0 + th * (c2 + th * c3))
    dp = d0 + th * (2.0 * c2 + th * (3.0 * c3))
    return p, dp


def hermite_curvature(th, s0, d0, s1, d1):
    """Second derivative of the cubic Hermite interpolant with respect to theta."""
    c2, c3 = _monomial(s0, d0, s1, d1)
    return 2.0 * c2 + th * (6.0 * c3)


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


def hermite_interior_max(s0, d0, s1, d1, turning=None, iterations: int = 3):
    """Largest value of the cubic Hermite interpolant inside (0, 1) where its slope turns from positive to
    non-positive (slopes d0, d1 per unit theta), -inf elsewhere; ``turning`` may restrict where it is sought.

    ``iterations`` Newton steps on p'(theta) = 0 from the secant estimate, without gradients (at a maximum dp/dtheta
    = 0, so the peak's gradient needs no d theta); masked entries are replaced before any arithmetic
    ("double where"), so gradients stay finite.
    """
    turns = (d0 > 0) & (d1 <= 0)
    turning = turns if turning is None else turning & turns
    s0, s1 = jnp.where(turning, s0, 0.0), jnp.where(turning, s1, 0.0)
    d0, d1 = jnp.where(turning, d0, 1.0), jnp.where(turning, d1, -1.0)
    sg = jax.lax.stop_gradient
    a0, b0, a1, b1 = sg(s0), sg(d0), sg(s1), sg(d1)
    th = jnp.clip(b0 / (b0 - b1), 0.0, 1.0)
    for _ in range(iterations):
        dp = hermite_poly(th, a0, b0, a1, b1)[1]
        ddp = hermite_curvature(th, a0, b0, a1, b1)
        step = dp / jnp.where(ddp < 0, ddp, -1.0)
        th = jnp.clip(th - jnp.where(ddp < 0, step, 0.0), 0.0, 1.0)
    return jnp.where(turning, hermite_poly(th, s0, d0, s1, d1)[0], -jnp.inf)


def hermite_value(theta, s0, d0, s1, d1):
    """Cubic Hermite interpolant at theta (slopes per unit theta)."""
    return hermite_poly(theta, s0, d0, s1, d1)[0]


# the cubic Hermite basis h00, h10, h01, h11 as polynomial coefficients in theta (lowest power first)
_BASIS = (np.array([1.0, 0.0, -3.0, 2.0]), np.array([0.0, 1.0, -2.0, 1.0]), np.array([0.0, 0.0, 3.0, -2.0]),
          np.array([0.0, 0.0, -1.0, 1.0]))


def _tail_primitives(k: int):
    """For each basis polynomial h, the coefficients of Q(u) = int_0^u h(1 - x) x^k dx, so that
    int_theta^1 h(t) (1 - t)^k dt = Q(1 - theta) without cancellation for short tails (numpy, exact small
    rationals in float64)."""
    def flip(h):  # coefficients of h(1 - x)
        out = np.zeros(len(h))
        for j, a in enumerate(h):
            out = P.polyadd(out, a * P.polypow(np.array([1.0, -1.0]), j))
        return out

    return [P.polyint(P.polymul(flip(h), P.polypow(np.array([0.0, 1.0]), k))) for h in _BASIS]


_TAIL = [_tail_primitives(k) for k in range(3)]


def hermite_tail_moments(theta, s0, d0, s1, d1, order: int = 2):
    """Integrals over [theta, 1] of the Hermite cubic p: (int p, int p (1 - t), ..., int p (1 - t)^(order - 1)),
    in units of the step (default: the first two). Over the tail tau = (1 - theta) dt of a step, the k-th
    of them times dt^(k+1) is the moment int F(s) (tau - s)^k ds of the interpolated function F."""
    u = 1.0 - theta

    def horner(c):
        acc = 0.0 * u + c[-1]
        for a in c[-2::-1]:
            acc = acc * u + a
        return acc

    coeffs = (s0, d0, s1, d1)
    return tuple(sum(cf * horner(c) for cf, c in zip(coeffs, _TAIL[k])) for k in range(order))
