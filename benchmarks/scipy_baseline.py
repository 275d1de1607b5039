"""The usual way, without lfwd_jax: scipy ``solve_ivp`` with located events, phase by phase.

Same physics as lfwd_jax.system (saw-tooth cone + near-field spring, buffer, uplift, flight, re-contact),
written directly as an ODE with terminal events. Used by the benchmarks as the baseline.
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

G = 9.81


def simulate_scipy(p: dict, duration: float = 0.04, rtol: float = 1e-8, atol: float = 1e-12, method: str = "LSODA"):
    """Return (s_max [m], Fb_max [N], t_first_uplift [s]) for params p (see benchmarks/throughput.py)."""
    m, M, k, c, Kl, Ku, Cl, Cu, Kp = (p[x] for x in ("m", "M", "k", "c", "K_l", "K_u", "C_l", "C_u", "K_p"))
    K = (Kl, Ku)
    C = (Cl, Cu)

    def rhs(t, y, contact, b):
        z0, v0, zp, vp, zn, delta, zpl = y
        Fb = k * (z0 - zp) + c * (v0 - vp) if contact else 0.0
        Fp = Kp * (zp - zn)
        dzn = (Fp - K[b] * (zn - zpl)) / C[b]
        ddelta = 0.0 if contact else -k / c * delta
        return [v0, G - Fb / m, vp, (Fb - Fp) / M, dzn, ddelta, 0.0]

    def node_velocity(y, b):
        return (Kp * (y[2] - y[4]) - K[b] * (y[4] - y[6])) / C[b]

    y = np.array([0.0, p["v1"], 0.0, 0.0, 0.0, 0.0, 0.0])
    t, contact, b = 0.0, True, 0
    s_max, F_max, t_up = 0.0, 0.0, np.nan
    for _ in range(200):
        if t >= duration:
            break
        ev = []

        def uplift(t, y, *_):
            return k * (y[0] - y[2]) + c * (y[1] - y[3])

        def recontact(t, y, *_, contact=contact):
            return y[2] + y[5] - y[0] if not contact else 1.0

        def reversal(t, y, *_, b=b):
            return node_velocity(y, b)

        for f, d in ((uplift, -1), (recontact, -1), (reversal, -1 if b == 0 else 1)):
            f.terminal, f.direction = True, d
            ev.append(f)
        if not contact:

            def never(t, y, *_):
                return 1.0

            never.terminal = False
            ev[0] = never
        sol = solve_ivp(rhs, (t, duration), y, method=method, rtol=rtol, atol=atol, events=ev, args=(contact, b),
                        dense_output=False, first_step=1e-7)
        zp = sol.y[2]
        s_max = max(s_max, zp.max())
        if contact:
            F_max = max(F_max, (k * (sol.y[0] - sol.y[2]) + c * (sol.y[1] - sol.y[3])).max())
        t, y = sol.t[-1], sol.y[:, -1].copy()
        if sol.status != 1:
            break
        hit = [i for i, te in enumerate(sol.t_events) if len(te)]
        i = hit[0]
        if i == 0 and contact:
            contact = False
            y[5] = y[0] - y[2]
            if np.isnan(t_up):
                t_up = t
        elif i == 1:
            contact = True
        elif i == 2:
            zy = y[4]
            r = K[b] / K[1 - b]
            y[6] = (1 - r) * zy + r * y[6]
            b = 1 - b
        t += 1e-12
    return s_max, F_max, t_up


def plate_acceleration_scipy(p: dict, t_eval, rtol: float = 1e-8, atol: float = 1e-12, method: str = "LSODA"):
    """Plate acceleration [m/s^2] at the times t_eval >= 0 [s] after impact (contact, uplift, reversals).

    The same ODE and events as :func:`simulate_scipy`; the weight is caught after its first rebound (no
    re-contact), as in a record of one drop.
    """
    m, M, k, c, Kl, Ku, Cl, Cu, Kp = (p[x] for x in ("m", "M", "k", "c", "K_l", "K_u", "C_l", "C_u", "K_p"))
    K, C = (Kl, Ku), (Cl, Cu)
    t_eval = np.asarray(t_eval, float)
    out = np.zeros_like(t_eval)

    def accel(y, contact, b):
        Fb = k * (y[0] - y[2]) + c * (y[1] - y[3]) if contact else 0.0
        return (Fb - Kp * (y[2] - y[4])) / M

    def rhs(t, y, contact, b):
        z0, v0, zp, vp, zn, zpl = y
        Fb = k * (z0 - zp) + c * (v0 - vp) if contact else 0.0
        Fp = Kp * (zp - zn)
        return [v0, G - Fb / m, vp, (Fb - Fp) / M, (Fp - K[b] * (zn - zpl)) / C[b], 0.0]

    y = np.array([0.0, p["v1"], 0.0, 0.0, 0.0, 0.0])
    t, contact, b, end = 0.0, True, 0, float(t_eval[-1])
    for _ in range(500):
        if t >= end:
            break

        def uplift(t, y, *_):
            return k * (y[0] - y[2]) + c * (y[1] - y[3]) if contact else 1.0

        def reversal(t, y, *_, b=b):
            return (Kp * (y[2] - y[4]) - K[b] * (y[4] - y[5])) / C[b]

        uplift.terminal, uplift.direction = True, -1
        reversal.terminal, reversal.direction = True, (-1 if b == 0 else 1)
        sel = (t_eval >= t) & (t_eval <= end)
        sol = solve_ivp(rhs, (t, end), y, method=method, rtol=rtol, atol=atol, events=[uplift, reversal],
                        args=(contact, b), dense_output=True, first_step=1e-7)
        t1 = sol.t[-1]
        sel &= t_eval <= t1
        if sel.any():
            Y = sol.sol(t_eval[sel])
            Fb = (k * (Y[0] - Y[2]) + c * (Y[1] - Y[3])) if contact else 0.0
            out[sel] = (Fb - Kp * (Y[2] - Y[4])) / M
        t, y = t1, sol.y[:, -1].copy()
        if sol.status != 1:
            break
        if len(sol.t_events[0]) and contact:
            contact = False
        elif len(sol.t_events[1]):
            zy = y[4]
            r = K[b] / K[1 - b]
            y[5] = (1 - r) * zy + r * y[5]
            b = 1 - b
        t += 1e-12
    return out
