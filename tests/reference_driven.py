"""Independent reference for the load-driven mode (numpy/scipy only).

The plate-soil equations are written out here (not taken from lfwd_jax): plate mass M on the cone
(K_i (zp - zpl) + C_i vp) or on the near-field spring K_p (zp - zn) with the massless node
C_i dzn/dt = K_p (zp - zn) - K_i (zn - zpl); i = loading or unloading by the sign of the node velocity.
The force is the piecewise-linear interpolant of the samples. solve_ivp (DOP853, rtol 1e-12) runs interval
by interval between samples (so the force's kinks fall on interval ends), with the node-velocity reversal
as a terminal event; at a reversal the new plastic offset follows from force continuity,
K_new (z_y - zpl_new) = K_old (z_y - zpl_old), and the integration restarts on the new branch.

reference_driven(p, force, fs) -> dict(zp, vp, zn at the samples, n_reversals); p is the parameter dict
of conftest.ref_params (M, K_l, K_u, C_l, C_u, K_p or None).
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp




def reference_driven(p, force, fs, rtol=1e-12):
    """zp, vp, zn at the samples for the piecewise-linear force; p from conftest.ref_params."""
    M, K, C, Kp = p["M"], (p["K_l"], p["K_u"]), (p["C_l"], p["C_u"]), p["K_p"]
    near = Kp is not None
    t_k = np.arange(len(force)) / fs

    def F_of(t):
        return np.interp(t, t_k, force)

    def node_rate(y, b, zpl):
        zp, vp, zn = y
        return (Kp * (zp - zn) - K[b] * (zn - zpl)) / C[b] if near else vp

    def rhs(t, y, b, zpl):
        zp, vp, zn = y
        Fsoil = Kp * (zp - zn) if near else K[b] * (zp - zpl) + C[b] * vp
        return [vp, (F_of(t) - Fsoil) / M, node_rate(y, b, zpl)]

    y, b, zpl = np.zeros(3), 0, 0.0
    out = [y.copy()]
    n_rev = 0
    for k in range(len(force) - 1):
        t, t_end = t_k[k], t_k[k + 1]
        while True:
            def ev(tt, yy, b=b, zpl=zpl):
                return (1 - 2 * b) * node_rate(yy, b, zpl)

            ev.terminal, ev.direction = True, -1
            sol = solve_ivp(rhs, (t, t_end), y, method="DOP853", args=(b, zpl), events=ev, rtol=rtol,
                            atol=1e-16, dense_output=False)
            if sol.status == 1 and sol.t_events[0][0] < t_end - 1e-15:
                t, y = sol.t_events[0][0], sol.y_events[0][0]
                zy = y[2] if near else y[0]
                new = 1 - b
                zpl = zy - K[b] / K[new] * (zy - zpl)  # K_new (z_y - zpl_new) = K_old (z_y - zpl_old)
                b = new
                n_rev += 1
                continue
            y = sol.y[:, -1]
            break
        out.append(y.copy())
    out = np.array(out)
    return dict(zp=out[:, 0], vp=out[:, 1], zn=out[:, 2], n_reversals=n_rev)
