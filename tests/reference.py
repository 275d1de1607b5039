"""Independent high-accuracy reference solver (numpy/scipy only) for the
piecewise-linear drop-weight / buffer / plate / soil-cone impact model.

Conventions: SI units, z positive DOWNWARD, displacements measured from rest
under dead weight, t = 0 at the first impact.

Method
------
Inside every phase (contact/flight x branch x plastic offset) the equations of
motion are linear with constant coefficients, dx/dt = A x + b.  With the
augmented state  x~ = [z0, v0, zp, vp, zn, 1]  this is  dx~/dt = A~ x~  and the
solution is propagated EXACTLY with the matrix exponential
(scipy.linalg.expm).  Event functions (buffer force, precompression stop,
flight gap, node velocity) are evaluated on a uniform bracketing grid
(h <= 1e-6 s and <= 1/100 of the fastest oscillation period; grid states are
obtained from exact powers of expm(A h)), sign changes are bracketed, and the
event time is refined with brentq on the exact solution expm(A s) x_n
(xtol = 1e-17 s).  Integration restarts at the event with the new phase.
Extrema (s_max, vp_max, Fb_max) are located as roots of the exact derivative
within the grid brackets.  Dissipated energy is integrated with 5-point
Gauss-Legendre on every grid sub-interval of the exact solution.

API
---
reference_solution(params, t_eval, *, catch=False, duration=None) -> dict

Notes
-----
* Samples are right-continuous at events; t_eval > duration gives NaN.
* Zeno protection: after 5000 phases, or more than 20 flights shorter than
  1e-9 s, the run ends; 'terminated_early' holds the time and later samples
  are NaN (does not occur for the standard cases within 0.06 s; it does occur
  e.g. for z0pre > m g / k bouncing on the stop after ~0.45 s).
* Reversals during the strongly damped free vibration of the plate after
  uplift are exact zero crossings of an exponentially decaying velocity; once
  |vp| is at round-off level (~1e-15 of its peak) their times are physically
  meaningless and ill-conditioned (an independent solve_ivp reproduces the
  early ones to ~1e-15 s but drifts on the late ones).  Compare event lists
  only where the cone force / velocity amplitude is significant
  ('event_details' gives Fcone/Fsoil at every event).
* A re-contact on a plate at rest (its node velocity at round-off level, either sign) is followed by the
  branch the landing drives the node into: the node's velocity RECONTACT_PROBE_S after the event, in the
  contact mode, decides, and a wrong branch reverses at the re-contact itself. Bracketing alone missed
  that reversal when the velocity was already of the new sign (a saw-tooth soil then stayed on the
  stiffer unloading branch through the whole second impact: its permanent set 46 % low).
"""
from __future__ import annotations

import math
import time

import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq

__all__ = ["reference_solution", "mechanical_energy"]

_N = 6
_IZ0, _IV0, _IZP, _IVP, _IZN, _ONE = range(_N)
_GLX, _GLW = np.polynomial.legendre.leggauss(5)
_GLX = 0.5 * (_GLX + 1.0)
_GLW = 0.5 * _GLW

_EVENT_XTOL = 1e-17       # brentq absolute tolerance on the in-bracket offset [s]
_SIMULT_TOL = 1e-13       # events closer than this are treated as simultaneous [s]
RECONTACT_PROBE_S = 1e-6  # after a re-contact, the node's direction is read this long after it [s]


def _e(i):
    r = np.zeros(_N)
    r[i] = 1.0
    return r


def _powers(Phi, J):
    """Stack [I, Phi, Phi^2, ..., Phi^J] by doubling (error ~ log2(J) eps)."""
    P = np.empty((J + 1, _N, _N))
    P[0] = np.eye(_N)
    P[1] = Phi
    n = 1
    while n < J:
        m = min(n, J - n)
        P[n + 1:n + 1 + m] = P[n] @ P[1:1 + m]
        n += m
    return P


class _Solver:
    def __init__(self, params, catch=False, h_max=1e-6, max_phases=5000,
                 min_flight=1e-9, max_short_flights=20):
        p = params
        self.m = float(p["m"])
        self.k = float(p["k"])
        self.c = float(p.get("c", 0.0) or 0.0)
        self.z0pre = float(p.get("z0pre", 0.0) or 0.0)
        self.v1 = float(p["v1"])
        self.g = float(p.get("g", 9.81))
        self.rigid = bool(p.get("rigid", False))
        if self.rigid:
            self.M = float(p.get("M", 1.0) or 1.0)
            self.K = (0.0, 0.0)
            self.C = (0.0, 0.0)
            self.Kp = None
        else:
            self.M = float(p["M"])
            self.K = (float(p["K_l"]), float(p["K_u"]))
            self.C = (float(p["C_l"]), float(p["C_u"]))
            self.Kp = None if p.get("K_p") is None else float(p["K_p"])
        self.nf = (self.Kp is not None) and not self.rigid
        if self.nf and min(self.C) <= 0.0:
            raise ValueError("near-field model needs C_l, C_u > 0 (massless node ODE)")
        if self.c < 0 or self.z0pre < 0:
            raise ValueError("c and z0pre must be >= 0")
        self.catch = bool(catch)
        self.h_max = float(h_max)
        self.max_phases = int(max_phases)
        self.min_flight = float(min_flight)
        self.max_short_flights = int(max_short_flights)
        self._phi_cache = {}

    # ------------------------------------------------------------------ rows
    def fb_row(self, contact):
        r = np.zeros(_N)
        if contact:
            r[_IZ0] = self.k
            r[_IV0] = self.c
            if not self.rigid:
                r[_IZP] = -self.k
                r[_IVP] = -self.c
        return r

    def stop_row(self):
        r = np.zeros(_N)
        r[_IZ0] = 1.0
        if not self.rigid:
            r[_IZP] = -1.0
        r[_ONE] = -self.z0pre
        return r

    def gap_row(self):  # + delta(t) added separately
        r = np.zeros(_N)
        r[_IZ0] = -1.0
        if not self.rigid:
            r[_IZP] = 1.0
        return r

    def vn_row(self, branch, zpl):
        r = np.zeros(_N)
        if self.rigid:
            return r
        if self.nf:
            K, C, Kp = self.K[branch], self.C[branch], self.Kp
            r[_IZP] = Kp / C
            r[_IZN] = -(Kp + K) / C
            r[_ONE] = K * zpl / C
        else:
            r[_IVP] = 1.0
        return r

    def fsoil_row(self, contact, branch, zpl):
        if self.rigid:
            return self.fb_row(contact)
        r = np.zeros(_N)
        if self.nf:
            r[_IZP] = self.Kp
            r[_IZN] = -self.Kp
        else:
            K, C = self.K[branch], self.C[branch]
            r[_IZP] = K
            r[_IVP] = C
            r[_ONE] = -K * zpl
        return r

    def cone_row(self, branch, zpl):
        """Cone force K_i (zn - zpl) + C_i vn as a row."""
        if self.rigid:
            return np.zeros(_N)
        K, C = self.K[branch], self.C[branch]
        r = C * self.vn_row(branch, zpl)
        zr = _IZN if self.nf else _IZP
        r[zr] += K
        r[_ONE] -= K * zpl
        return r

    def matrix(self, contact, branch, zpl):
        A = np.zeros((_N, _N))
        fb = self.fb_row(contact)
        A[_IZ0, _IV0] = 1.0
        A[_IV0, :] = -fb / self.m
        A[_IV0, _ONE] += self.g
        if not self.rigid:
            K, C = self.K[branch], self.C[branch]
            A[_IZP, _IVP] = 1.0
            A[_IVP, :] = fb / self.M
            if self.nf:
                A[_IVP, _IZP] -= self.Kp / self.M
                A[_IVP, _IZN] += self.Kp / self.M
                A[_IZN, :] = self.vn_row(branch, zpl)
            else:
                A[_IVP, _IZP] -= K / self.M
                A[_IVP, _IVP] -= C / self.M
                A[_IVP, _ONE] += K * zpl / self.M
                A[_IZN, _IVP] = 1.0
        return A

    def step_for(self, A):
        lam = np.linalg.eigvals(A)
        wmax = float(np.max(np.abs(lam.imag))) if lam.size else 0.0
        h = self.h_max
        if wmax > 0:
            h = min(h, 2.0 * math.pi / wmax / 100.0)
        return h

    # --------------------------------------------------------------- phases
    def delta_fun(self, t):
        """Buffer compression in flight (vectorised in absolute time t)."""
        t = np.asarray(t, dtype=float)
        if self.c > 0:
            d = self.delta_sep * np.exp(-self.k * (t - self.t_sep) / self.c)
            return np.maximum(self.z0pre, d)
        return np.full_like(t, self.z0pre)

    def run_phase(self, t0, x0, contact, branch, zpl, just, t_limit, want_extrema):
        A = self.matrix(contact, branch, zpl)
        h = self.step_for(A)
        Phi = expm(A * h)
        Eg = expm(A[None] * (h * _GLX)[:, None, None])  # Gauss nodes on a full step
        T = t_limit - t0

        # event specs: (name, row, direction, uses_delta)
        specs = []
        if contact:
            specs.append(("uplift_force", self.fb_row(True), -1, False))
            specs.append(("uplift_stop", self.stop_row(), -1, False))
        else:
            if not (self.catch and self.ever_uplift):
                specs.append(("recontact", self.gap_row(), -1, True))
        if not self.rigid:
            if branch == 0:
                specs.append(("reversal_lu", self.vn_row(branch, zpl), -1, False))
            else:
                specs.append(("reversal_ul", self.vn_row(branch, zpl), +1, False))

        # extrema specs: (name, q_row, dq_row)
        ext = []
        if want_extrema:
            if not self.rigid:
                ext.append(("s_max", _e(_IZP), _e(_IZP) @ A))
                ext.append(("vp_max", _e(_IVP), _e(_IVP) @ A))
            if contact:
                fb = self.fb_row(True)
                ext.append(("Fb_max", fb, fb @ A))

        # dissipation integrand sum coef*(row.x)^2
        qrows = []
        if contact and self.c > 0:
            r = np.zeros(_N)
            r[_IV0] = 1.0
            if not self.rigid:
                r[_IVP] = -1.0
            qrows.append((self.c, r))
        if not self.rigid and self.C[branch] > 0:
            qrows.append((self.C[branch], self.vn_row(branch, zpl)))

        def dissip(Xn):
            w = np.zeros(Xn.shape[:-1])
            for cf, r in qrows:
                w = w + cf * (Xn @ r) ** 2
            return w

        chunk_starts = []          # (tau_q, x_q)
        Pcache = {}
        tau_q = 0.0
        xq = np.array(x0, dtype=float)
        J = 64
        first = True
        E_diss = 0.0
        result_event = None
        while True:
            chunk_starts.append((tau_q, xq.copy()))
            if J not in Pcache:
                Pcache[J] = _powers(Phi, J)
            P = Pcache[J]
            X = np.einsum("jab,b->ja", P, xq)
            taus = tau_q + h * np.arange(J + 1)
            at_end = False
            if taus[-1] >= T * (1 - 1e-15) or taus[-1] >= T:
                nin = int(np.searchsorted(taus, T, side="left"))  # taus[:nin] < T
                nin = min(max(nin, 1), J)
                X = X[:nin + 1].copy()
                taus = taus[:nin + 1].copy()
                taus[nin] = T
                X[nin] = expm(A * (T - taus[nin - 1])) @ X[nin - 1]
                at_end = True
            else:
                # exact chunk end state (prevents drift between chunks)
                X[-1] = expm(A * taus[-1]) @ x0
            tabs = t0 + taus

            # ---- event detection
            hits = []
            nmin = None
            for name, row, dr, usesd in specs:
                G = X @ row
                if usesd:
                    G = G + self.delta_fun(tabs)
                if first and name in just:
                    G[0] = 0.0
                if dr < 0:
                    msk = (G[:-1] > 0) & (G[1:] <= 0)
                else:
                    msk = (G[:-1] < 0) & (G[1:] >= 0)
                idx = np.flatnonzero(msk)
                if idx.size:
                    n = int(idx[0])
                    hits.append((n, name, row, dr, usesd, G[n]))
                    nmin = n if nmin is None else min(nmin, n)
            if nmin is not None:
                cands = []
                for n, name, row, dr, usesd, g0 in hits:
                    if n != nmin:
                        continue
                    xn = X[n]
                    tn = tabs[n]

                    def f(s, row=row, usesd=usesd, xn=xn, tn=tn):
                        v = row @ (expm(A * s) @ xn)
                        if usesd:
                            v += float(self.delta_fun(tn + s))
                        return v

                    L = taus[n + 1] - taus[n]
                    fa = f(0.0) if g0 != 0.0 else g0
                    fb_ = f(L)
                    if fa == 0.0:
                        s = 0.0
                    elif fb_ == 0.0 or np.sign(fb_) == np.sign(fa):
                        s = L
                    else:
                        s = brentq(f, 0.0, L, xtol=_EVENT_XTOL, rtol=8.9e-16, maxiter=200)
                    cands.append((s, name))
                cands.sort(key=lambda c_: c_[0])
                smin = min(s for s, _ in cands)
                names = [nm for s, nm in cands if s <= smin + _SIMULT_TOL]
                n = nmin
                x_ev = expm(A * smin) @ X[n]
                X = np.vstack([X[:n + 1], x_ev[None]])
                taus = np.concatenate([taus[:n + 1], [taus[n] + smin]])
                tabs = t0 + taus
                result_event = (t0 + taus[-1], names, x_ev)
                at_end = True
                if smin == 0.0:  # zero-length last interval; drop duplicate
                    X = X[:-1] if X.shape[0] > 1 else X
                    taus = taus[:-1] if taus.shape[0] > 1 else taus
                    tabs = t0 + taus

            # ---- extrema
            for name, qr, dqr in ext:
                Q = X @ qr
                im = int(np.argmax(Q))
                self._cand(name, float(Q[im]), float(tabs[im]))
                D = X @ dqr
                idx = np.flatnonzero((D[:-1] > 0) & (D[1:] <= 0))
                for n in idx:
                    xn = X[n]
                    L = taus[n + 1] - taus[n]

                    def fd(s, xn=xn):
                        return dqr @ (expm(A * s) @ xn)

                    da, db = fd(0.0), fd(L)
                    if da > 0 and db < 0:
                        s = brentq(fd, 0.0, L, xtol=1e-17, rtol=8.9e-16, maxiter=200)
                    else:
                        s = 0.0 if da <= 0 else L
                    xs = expm(A * s) @ xn
                    self._cand(name, float(qr @ xs), float(tabs[n] + s))

            # ---- dissipation (Gauss-Legendre on each sub-interval)
            if qrows and X.shape[0] > 1:
                nint = X.shape[0] - 1
                if nint > 1:
                    Xg = np.einsum("gab,nb->nga", Eg, X[:nint - 1])
                    E_diss += float(np.sum(dissip(Xg) @ _GLW) * h)
                L = taus[-1] - taus[-2]
                if L > 0:
                    Eg2 = expm(A[None] * (L * _GLX)[:, None, None])
                    Xg2 = np.einsum("gab,b->ga", Eg2, X[nint - 1])
                    E_diss += float(dissip(Xg2) @ _GLW * L)

            if at_end:
                break
            tau_q = taus[-1]
            xq = X[-1].copy()
            first = False
            J = min(2 * J, 1024)

        t_end = t0 + (taus[-1] if result_event is None else (result_event[0] - t0))
        return dict(A=A, t0=t0, x0=np.array(x0, float), t_end=t_end,
                    chunk_starts=chunk_starts, event=result_event,
                    x_end=X[-1].copy(), E_diss=E_diss)

    def _cand(self, name, val, t):
        if val > self.extrema[name][0]:
            self.extrema[name] = (val, t)

    # ------------------------------------------------------------------ run
    def solve(self, t_eval, duration):
        t_eval = np.asarray(t_eval, dtype=float)
        if duration is None:
            duration = float(t_eval[-1])
        duration = float(duration)
        self.extrema = {"s_max": (-np.inf, np.nan), "vp_max": (-np.inf, np.nan),
                        "Fb_max": (-np.inf, np.nan)}
        self.ever_uplift = False
        self.delta_sep = self.z0pre
        self.t_sep = 0.0

        x = np.array([self.z0pre, self.v1, 0.0, 0.0, 0.0, 1.0])
        contact, branch, zpl = True, 0, 0.0
        t = 0.0
        just = set()
        phases = []
        events = []
        details = []
        E_diss = 0.0
        short_flights = 0
        terminated = None
        t_first_uplift = np.nan
        while True:
            ph = self.run_phase(t, x, contact, branch, zpl, just, duration, True)
            ph.update(contact=contact, branch=branch, zpl=zpl,
                      delta_sep=self.delta_sep, t_sep=self.t_sep)
            phases.append(ph)
            E_diss += ph["E_diss"]
            if not contact and self.c > 0:
                # relaxation of the massless top plate: 0.5 k (d_start^2 - d_end^2)
                d0 = float(self.delta_fun(ph["t0"]))
                d1 = float(self.delta_fun(ph["t_end"]))
                E_diss += 0.5 * self.k * (d0 * d0 - d1 * d1)
            if ph["event"] is None:
                break
            t_ev, names, x_ev = ph["event"]
            x_ev = x_ev.copy()
            if not self.nf:
                x_ev[_IZN] = x_ev[_IZP]
            if self.rigid:
                x_ev[_IZP:_IZN + 1] = 0.0
            Fs_before = self.fsoil_row(contact, branch, zpl) @ x_ev
            Fc_before = self.cone_row(branch, zpl) @ x_ev
            just = set()
            ups = [n for n in names if n.startswith("uplift")]
            if ups:
                kind = ups[0]  # names are sorted by located time
                contact = False
                d = x_ev[_IZ0] - (0.0 if self.rigid else x_ev[_IZP])
                self.delta_sep = max(self.z0pre, d) if kind == "uplift_stop" else d
                if self.c == 0.0:
                    self.delta_sep = self.z0pre
                self.t_sep = t_ev
                if not self.ever_uplift:
                    t_first_uplift = t_ev
                self.ever_uplift = True
                just.add("recontact")
                events.append((t_ev, kind))
            if "recontact" in names:
                if t_ev - ph["t0"] < self.min_flight and ph["contact"] is False:
                    short_flights += 1
                contact = True
                events.append((t_ev, "recontact"))
                if not self.rigid and not any(n.startswith("reversal") for n in names):
                    # the weight may land on a plate that has come to rest: its node velocity is then at
                    # round-off level with either sign, and the landing drives it down at once. A sign change
                    # cannot be bracketed from there, so the branch follows the direction the node takes just
                    # after the landing (RECONTACT_PROBE_S in the new mode: far below any period)
                    x_probe = expm(self.matrix(True, branch, zpl) * RECONTACT_PROBE_S) @ x_ev
                    vn = self.vn_row(branch, zpl) @ x_probe
                    if (branch == 0 and vn < 0) or (branch == 1 and vn > 0):
                        names = list(names) + ["reversal_lu" if branch == 0 else "reversal_ul"]
            if "reversal_lu" in names:
                zy = x_ev[_IZN] if self.nf else x_ev[_IZP]
                r = self.K[0] / self.K[1]
                zpl = (1.0 - r) * zy + r * zpl
                branch = 1
                just.add("reversal_ul")
                events.append((t_ev, "reversal_lu"))
            elif "reversal_ul" in names:
                zy = x_ev[_IZN] if self.nf else x_ev[_IZP]
                r = self.K[1] / self.K[0]
                zpl = (1.0 - r) * zy + r * zpl
                branch = 0
                just.add("reversal_lu")
                events.append((t_ev, "reversal_ul"))
            Fs_after = self.fsoil_row(contact, branch, zpl) @ x_ev
            Fc_after = self.cone_row(branch, zpl) @ x_ev
            details.append(dict(t=t_ev, kinds=list(names), x=x_ev.copy(),
                                Fsoil_before=Fs_before, Fsoil_after=Fs_after,
                                Fcone_before=Fc_before, Fcone_after=Fc_after))
            x = x_ev
            t = t_ev
            if len(phases) >= self.max_phases or short_flights > self.max_short_flights:
                terminated = t
                break
            # (an event exactly at `duration` is followed by a zero-length
            #  phase so that the last sample is right-continuous)

        out = self._sample(phases, t_eval, duration, terminated)
        ex = self.extrema
        out.update(
            events=events,
            event_details=details,
            s_max=(0.0 if self.rigid else ex["s_max"][0]),
            t_s_max=(0.0 if self.rigid else ex["s_max"][1]),
            vp_max=(0.0 if self.rigid else ex["vp_max"][0]),
            Fb_max=ex["Fb_max"][0], t_Fb_max=ex["Fb_max"][1],
            t_first_uplift=t_first_uplift,
            zpl_end=zpl,
            E_diss_total=E_diss,
            E0=self.energy_state(np.array([self.z0pre, self.v1, 0, 0, 0, 1.0]),
                                 True, 0, 0.0, 0.0),
            E_end=self.energy_state(phases[-1]["x_end"], phases[-1]["contact"],
                                    phases[-1]["branch"], phases[-1]["zpl"],
                                    phases[-1]["t_end"]),
            n_phases=len(phases),
            terminated_early=terminated,
        )
        return out

    def energy_state(self, x, contact, branch, zpl, t):
        z0, v0, zp, vp, zn = x[:5]
        if self.rigid:
            zp = vp = zn = 0.0
        if not self.nf:
            zn = zp
        if contact:
            d = z0 - zp
        else:
            d = float(self.delta_fun(t))
        E = 0.5 * self.m * v0 ** 2 - self.m * self.g * z0 + 0.5 * self.k * d * d
        if not self.rigid:
            E += 0.5 * self.M * vp ** 2 + 0.5 * self.K[branch] * (zn - zpl) ** 2
            if self.nf:
                E += 0.5 * self.Kp * (zp - zn) ** 2
        return E

    def _sample(self, phases, t_eval, duration, terminated):
        n = t_eval.size
        keys = ["z0", "v0", "zp", "vp", "zn", "ap", "Fb", "Fsoil", "contact",
                "branch", "zpl", "delta"]
        out = {k: np.full(n, np.nan) for k in keys}
        out["t"] = t_eval.copy()
        t_stop = duration if terminated is None else terminated
        for i, ph in enumerate(phases):
            last = i == len(phases) - 1
            lo, hi = ph["t0"], ph["t_end"]
            if last and terminated is None:
                sel = np.flatnonzero((t_eval >= lo) & (t_eval <= hi))
            else:
                sel = np.flatnonzero((t_eval >= lo) & (t_eval < hi))
            sel = sel[t_eval[sel] <= t_stop]
            if sel.size == 0:
                continue
            A = ph["A"]
            cs_t = np.array([c[0] for c in ph["chunk_starts"]])
            cs_x = np.array([c[1] for c in ph["chunk_starts"]])
            tau = t_eval[sel] - lo
            q = np.clip(np.searchsorted(cs_t, tau, side="right") - 1, 0, len(cs_t) - 1)
            s = tau - cs_t[q]
            E = expm(A[None] * s[:, None, None])
            X = np.einsum("nab,nb->na", E, cs_x[q])
            contact, branch, zpl = ph["contact"], ph["branch"], ph["zpl"]
            if self.rigid:
                X[:, _IZP:_IZN + 1] = 0.0
            elif not self.nf:
                X[:, _IZN] = X[:, _IZP]
            out["z0"][sel] = X[:, _IZ0]
            out["v0"][sel] = X[:, _IV0]
            out["zp"][sel] = X[:, _IZP]
            out["vp"][sel] = X[:, _IVP]
            out["zn"][sel] = X[:, _IZN]
            out["ap"][sel] = X @ A[_IVP]
            out["Fb"][sel] = X @ self.fb_row(contact)
            out["Fsoil"][sel] = X @ self.fsoil_row(contact, branch, zpl)
            out["contact"][sel] = 1.0 if contact else 0.0
            out["branch"][sel] = float(branch)
            out["zpl"][sel] = zpl
            if contact:
                out["delta"][sel] = X[:, _IZ0] - X[:, _IZP]
            else:
                self.delta_sep, self.t_sep = ph["delta_sep"], ph["t_sep"]
                out["delta"][sel] = self.delta_fun(t_eval[sel])
        return out


def reference_solution(params: dict, t_eval: np.ndarray, *, catch: bool = False,
                       duration: float | None = None) -> dict:
    """Reference solution sampled at t_eval (right-continuous at events).

    Returns arrays 't','z0','v0','zp','vp','zn','ap','Fb','Fsoil','contact',
    'branch','zpl','delta' and scalars 'events' [(t, kind)], 's_max',
    'Fb_max', 't_first_uplift', 'vp_max', 'zpl_end' (+ diagnostics
    't_s_max', 't_Fb_max', 'E0', 'E_end', 'E_diss_total', 'event_details',
    'n_phases', 'terminated_early').
    """
    solver = _Solver(params, catch=catch)
    return solver.solve(t_eval, duration)


def mechanical_energy(params, sol):
    """Mechanical energy time series of a sampled solution (linear-cone use)."""
    s = _Solver(params)
    m, k, g = s.m, s.k, s.g
    E = 0.5 * m * sol["v0"] ** 2 - m * g * sol["z0"] + 0.5 * k * sol["delta"] ** 2
    if not s.rigid:
        K = np.where(sol["branch"] > 0.5, s.K[1], s.K[0])
        E = E + 0.5 * s.M * sol["vp"] ** 2 + 0.5 * K * (sol["zn"] - sol["zpl"]) ** 2
        if s.nf:
            E = E + 0.5 * s.Kp * (sol["zp"] - sol["zn"]) ** 2
    return E


# =========================================================================
# self-checks
# =========================================================================
def _rigid_closed_form(m, k, c, v1, g):
    """m x'' + c x' + k x = m g, x(0)=0, x'(0)=v1 (underdamped).  Returns
    (Fb_max, t_Fb_max, t_uplift) with Fb = k x + c x'."""
    w = math.sqrt(k / m)
    zeta = c / (2 * math.sqrt(k * m))
    sig = zeta * w
    wd = w * math.sqrt(1 - zeta ** 2)
    xs = g / w ** 2
    a = -xs
    b = (v1 + sig * a) / wd

    def x(t):
        return xs + math.exp(-sig * t) * (a * math.cos(wd * t) + b * math.sin(wd * t))

    def xd(t):
        e = math.exp(-sig * t)
        return e * ((-sig * a + wd * b) * math.cos(wd * t) + (-sig * b - wd * a) * math.sin(wd * t))

    def xdd(t):
        return g - (c * xd(t) + k * x(t)) / m

    Fb = lambda t: k * x(t) + c * xd(t)
    dFb = lambda t: k * xd(t) + c * xdd(t)
    tt = np.linspace(0, 2 * math.pi / wd, 20001)
    dv = np.array([dFb(t) for t in tt])
    i = int(np.flatnonzero((dv[:-1] > 0) & (dv[1:] <= 0))[0])
    tm = brentq(dFb, tt[i], tt[i + 1], xtol=1e-17, rtol=8.9e-16)
    fv = np.array([Fb(t) for t in tt])
    j = int(np.flatnonzero((fv[:-1] > 0) & (fv[1:] <= 0))[0])
    tu = brentq(Fb, tt[j], tt[j + 1], xtol=1e-17, rtol=8.9e-16)
    return Fb(tm), tm, tu


def _independent_ivp(params, t_eval, duration):
    """Independent solve_ivp (DOP853, rtol 1e-13) solution written directly
    from the physics (no matrices): contact/flight with zero-force uplift,
    re-contact, saw-tooth reversals, optional near field.  z0pre = 0 only.
    Returns (array [z0, v0, zp, vp, zn] at t_eval, events)."""
    from scipy.integrate import solve_ivp
    m, M, k, c, g = params["m"], params["M"], params["k"], params["c"], params["g"]
    Ks, Cs, Kp = (params["K_l"], params["K_u"]), (params["C_l"], params["C_u"]), params["K_p"]
    assert params.get("z0pre", 0.0) == 0.0 and c > 0
    st = dict(contact=True, br=0, zpl=0.0, tsep=0.0, dsep=0.0)

    def vn_of(y):
        K, C = Ks[st["br"]], Cs[st["br"]]
        if Kp is None:
            return y[3]
        return (Kp * (y[2] - y[4]) - K * (y[4] - st["zpl"])) / C

    def rhs(t, y):
        z0, v0, zp, vp, zn = y
        K, C = Ks[st["br"]], Cs[st["br"]]
        Fb = k * (z0 - zp) + c * (v0 - vp) if st["contact"] else 0.0
        if Kp is None:
            ap = (Fb - K * (zp - st["zpl"]) - C * vp) / M
            dzn = vp
        else:
            ap = (Fb - Kp * (zp - zn)) / M
            dzn = vn_of(y)
        return [v0, g - Fb / m, vp, ap, dzn]

    def ev_up(t, y):
        return k * (y[0] - y[2]) + c * (y[1] - y[3]) if st["contact"] else 1.0
    ev_up.terminal, ev_up.direction = True, -1

    def ev_gap(t, y):
        if st["contact"]:
            return 1.0
        return y[2] + st["dsep"] * math.exp(-k * (t - st["tsep"]) / c) - y[0]
    ev_gap.terminal, ev_gap.direction = True, -1

    def ev_lu(t, y):
        return vn_of(y) if st["br"] == 0 else 1.0
    ev_lu.terminal, ev_lu.direction = True, -1

    def ev_ul(t, y):
        return vn_of(y) if st["br"] == 1 else -1.0
    ev_ul.terminal, ev_ul.direction = True, +1

    t, y = 0.0, np.array([0.0, params["v1"], 0.0, 0.0, 0.0])
    out = np.full((5, t_eval.size), np.nan)
    events = []
    atol = [1e-16, 1e-14, 1e-16, 1e-14, 1e-16]
    while t < duration:
        sol = solve_ivp(rhs, (t, duration), y, method="DOP853", rtol=1e-13, atol=atol,
                        events=[ev_up, ev_gap, ev_lu, ev_ul], dense_output=True)
        te = sol.t[-1]
        sel = (t_eval >= t) & (t_eval <= te)
        out[:, sel] = sol.sol(t_eval[sel])
        if sol.status != 1:
            break
        y = sol.y[:, -1].copy()
        which = [i for i in range(4) if sol.t_events[i].size]
        i = min(which, key=lambda i: sol.t_events[i][0])
        if i == 0:
            st.update(contact=False, tsep=te, dsep=y[0] - y[2])
            events.append((te, "uplift_force"))
        elif i == 1:
            st.update(contact=True)
            events.append((te, "recontact"))
        else:
            zy = y[4] if Kp is not None else y[2]
            if i == 2:
                r = Ks[0] / Ks[1]
                st.update(br=1, zpl=(1 - r) * zy + r * st["zpl"])
                events.append((te, "reversal_lu"))
            else:
                r = Ks[1] / Ks[0]
                st.update(br=0, zpl=(1 - r) * zy + r * st["zpl"])
                events.append((te, "reversal_ul"))
        t = te
    return out, events


def _compare_ivp(params, r, t_eval, duration):
    ivp, ev = _independent_ivp(params, t_eval, duration)
    ref_ev = r["events"]
    n = min(len(ev), len(ref_ev))
    same = all(a[1] == b[1] for a, b in zip(ev, ref_ev)) and len(ev) == len(ref_ev)
    dt_ev = max((abs(a[0] - b[0]) for a, b in zip(ev[:n], ref_ev[:n])), default=0.0)
    print(f"  independent solve_ivp: {len(ev)} events (ref {len(ref_ev)}), same kinds/order: "
          f"{same}, max |dt_event| = {dt_ev:.2e} s")
    for i, nm in enumerate(["z0", "v0", "zp", "vp", "zn"]):
        d = np.nanmax(np.abs(ivp[i] - r[nm])) / np.nanmax(np.abs(r[nm]))
        print(f"    max|ivp-ref|/max|ref| {nm}: {d:.2e}")


if __name__ == "__main__":
    g = 9.81
    v1 = math.sqrt(2 * g * 0.72)
    dt = 1e-5
    t_eval = np.arange(0, 0.06 + dt / 2, dt)

    print("=== 1. rigid plate vs closed-form damped SDOF ===")
    pr = dict(m=10.0, M=20.0, k=3.7e5, c=100.0, z0pre=0.0, v1=v1, g=g,
              K_l=0, C_l=0, K_u=0, C_u=0, K_p=None, rigid=True)
    t1 = time.perf_counter()
    r = reference_solution(pr, t_eval)
    t1 = time.perf_counter() - t1
    Fm, tm, tu = _rigid_closed_form(pr["m"], pr["k"], pr["c"], v1, g)
    print(f"Fb_max ref={r['Fb_max']:.15e} closed={Fm:.15e} rel={abs(r['Fb_max'] / Fm - 1):.2e}")
    print(f"t_Fbmax ref={r['t_Fb_max']:.15e} closed={tm:.15e}")
    print(f"t_uplift ref={r['t_first_uplift']:.15e} closed={tu:.15e} "
          f"rel={abs(r['t_first_uplift'] / tu - 1):.2e}")
    print("events:", r["events"][:6], " runtime %.3f s" % t1)
    # sampled Fb vs closed form
    w = math.sqrt(pr["k"] / pr["m"])
    assert abs(r["Fb_max"] / Fm - 1) < 1e-9 and abs(r["t_first_uplift"] / tu - 1) < 1e-9

    print("\n=== 2. linear cone, no near field: energy balance ===")
    pc = dict(m=10.0, M=20.0, k=3.7e5, c=100.0, z0pre=0.0, v1=v1, g=g,
              K_l=2e7, C_l=2.8e4, K_u=2e7, C_u=2.8e4, K_p=None, rigid=False)
    t1 = time.perf_counter()
    r = reference_solution(pc, t_eval)
    t1 = time.perf_counter() - t1
    bal = r["E0"] - r["E_diss_total"] - r["E_end"]
    print(f"E0={r['E0']:.15e} E_diss={r['E_diss_total']:.15e} E_end={r['E_end']:.15e}")
    print(f"energy residual={bal:.3e}  rel={abs(bal) / r['E0']:.2e}")
    Es = mechanical_energy(pc, r)
    print(f"sampled E(0)={Es[0]:.15e} E(end)={Es[-1]:.15e}")
    print("events:", [(f"{t:.12e}", k) for t, k in r["events"]])
    print(f"s_max={r['s_max']:.15e} at {r['t_s_max']:.12e}  Fb_max={r['Fb_max']:.12e} "
          f"vp_max={r['vp_max']:.12e} t_first_uplift={r['t_first_uplift']:.15e}")
    print("runtime (0.06 s, dt=1e-5): %.3f s" % t1)
    assert abs(bal) / r["E0"] < 1e-8
    print(f"ap(0)={r['ap'][0]:.12e}  expected (k z0pre + c v1)/M = {(pc['c'] * v1) / pc['M']:.12e}")
    _compare_ivp(pc, r, t_eval, 0.06)

    print("\n=== 3. saw-tooth cone with near field ===")
    ps = dict(m=10.0, M=20.0, k=3.7e5, c=100.0, z0pre=0.0, v1=v1, g=g,
              K_l=2e7, C_l=2.8e4, K_u=4e7, C_u=4e4, K_p=8e7, rigid=False)
    t1 = time.perf_counter()
    r = reference_solution(ps, t_eval)
    t1 = time.perf_counter() - t1
    print("events:")
    for t, k_ in r["events"]:
        print(f"   {t:.15e}  {k_}")
    print(f"s_max={r['s_max']:.15e} at t={r['t_s_max']:.12e}; zpl_end={r['zpl_end']:.15e}")
    print(f"Fb_max={r['Fb_max']:.12e} vp_max={r['vp_max']:.12e} "
          f"t_first_uplift={r['t_first_uplift']:.15e}")
    worst_s = worst_c = 0.0
    for d in r["event_details"]:
        if any(k_.startswith("reversal") for k_ in d["kinds"]):
            scale = max(abs(d["Fcone_before"]), 1.0)
            worst_s = max(worst_s, abs(d["Fsoil_after"] - d["Fsoil_before"]))
            worst_c = max(worst_c, abs(d["Fcone_after"] - d["Fcone_before"]) / scale)
            Ksb = d["Fcone_before"]
    print(f"soil-force jump at reversals (max abs) = {worst_s:.3e} N; "
          f"cone-force jump rel = {worst_c:.3e}")
    # sampled-continuity check: evaluate 1e-9 s either side of each reversal
    trev = np.array([t for t, k_ in r["events"] if k_.startswith("reversal")])
    if trev.size:
        tt = np.sort(np.concatenate([trev - 1e-9, trev + 1e-9]))
        rr = reference_solution(ps, tt, duration=0.06)
        jumps = np.abs(rr["Fsoil"][1::2] - rr["Fsoil"][0::2])
        print(f"sampled soil force change across reversals (+-1 ns): max {jumps.max():.3e} N "
              f"(|Fsoil| max {np.nanmax(np.abs(r['Fsoil'])):.3e} N)")
    _compare_ivp(ps, r, t_eval, 0.06)
    en = r["E0"] - r["E_diss_total"] - r["E_end"]
    print(f"(hysteretic) energy lost in saw-tooth = {en:.6e} J (>= 0 expected)")
    print("runtime (0.06 s, dt=1e-5): %.3f s" % t1)
