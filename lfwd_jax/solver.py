"""How the piecewise-linear system is solved: one jitted fixed-step ``lax.scan`` per drop, float64.

Exact propagators. Each of the four linear modes (contact/flight x loading/unloading) has an exact
discrete propagator y(t + dt) = Phi y(t) on the augmented state y = [z0, v0, zp, vp, zn, 1, zpl] (gravity and
the plastic offset ride along as constant entries). Phi is computed once per run, outside the scan, by
scaling and squaring a Taylor series (fixed cost, so it vmaps). Inside the scan a step is elementwise
arithmetic on scalars: the coefficients of the mode in force are selected with ``jnp.where`` and applied.
Between switches the solution is therefore exact at any dt; all error comes from where a switch falls.

Switching (``switching="masked"``). After the step is taken in the current mode, the four switching
functions are evaluated at both ends with their rates: the buffer force (zero-force uplift, eq 16), the
precompression stop (eq 17), the gap between weight and top plate (re-contact) and the node velocity
(saw-tooth reversal, eqs 5-7). The earliest crossing is located inside the step, at the fraction theta of
the step, as the root of the cubic Hermite interpolant of its switching function. The new mode is chosen
with ``jnp.where`` and the step is corrected for the part (1 - theta) dt it spent in the wrong mode:
- uplift (zero force or stop) and re-contact: the buffer force over (1 - theta) dt that the wrong mode
  applied (or omitted) is removed (or added) through its impulse and moments, with the new mode's reaction
  to it to second order in the tail (:func:`_impulse_response`). Where the force jumps (re-contact, the
  stop of eq 17) this carries the event-time term of the gradient that plain masking drops (MODEL_NOTES
  item 8).
- reversal: the plastic offset is set with the node position interpolated at theta, so eq (5) holds at the
  located reversal, not at the end of the step, and the tail is redone in the new branch (the massless
  node exactly, the plate on the cone by the integrated force difference).
The remaining error is at most second order in dt at each event (the uplift and re-contact corrections are
third order in the tail without near field; docs/accuracy.md shows how it falls with dt).

Smooth switching (``switching="smooth"``). The phase logic and the located events are the same, but
the change of the buffer force at uplift and re-contact is spread over ``smooth_width`` seconds: each step
blends the contact and flight propagators with a contact weight w, a logistic of the estimated time to
the next located uplift/re-contact (or of the time since the last one), equal to 1/2 at the event. No
impulse correction is applied. It tends to masked switching as the width goes to 0. Saw-tooth reversals,
where the force is continuous, are handled as in masked mode.

No Python loop runs over time steps and no host callback runs inside the scan, so ``jit``, ``vmap``,
``grad`` and ``jacfwd`` apply to :func:`simulate_system` and to everything built on it.
"""
from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import check, pytree_dataclass, static_field
from .errors import ParameterError
from .hermite import hermite_interior_max, hermite_poly, hermite_root, hermite_tail_moments, hermite_value
from .system import (
    N_AUG,
    N_DRIVEN,
    N_STATE,
    System,
    driven_mode_field,
    linear_matrix,
    mode_field,
    mode_matrix,
    node_acceleration,
    reversal_offset,
    soil_force_rate,
    vector_field,
)

SWITCHING = ("masked", "smooth")

#: Round-off tolerance [m] on the gap between weight and top plate before a re-contact is declared.
GAP_TOL = 1e-13

#: Round-off tolerance [m/s] on the node velocity before a saw-tooth reversal is declared. A plate at rest
#: has a node velocity of round-off size (1e-18 to 1e-15 m/s) whose sign flips at random; such a flip is not
#: a reversal, and taking it would push a real switch in the same step (a re-contact) into the next step.
#: A real reversal that ends a step less than this beyond its crossing is taken at the start of the next
#: one (moving the node by less than REV_TOL * dt on the old branch).
REV_TOL = 1e-12

#: Time [s] after a re-contact at which the node's velocity, extrapolated in the contact mode, decides whether
#: the landing reverses the saw-tooth branch at once (as in tests/reference.py): far below any period.
LANDING_PROBE_S = 1e-6

#: Event codes of the ``event`` series (0 = no event in the step ending at that sample).
EVENTS = ("none", "uplift_force", "uplift_stop", "recontact", "reversal")

#: Layout of the record packed at each grid point: the carried state, then what is observed there.
CARRY_KEYS = ("z0", "v0", "zp", "vp", "zn", "one", "zpl", "contact", "branch", "delta", "nsep", "t_sep", "t_switch")
OBS_KEYS = ("a0", "ap", "jerk", "vn", "Fb", "dFb", "Fs", "dFs", "event", "weight", "zp_event", "vp_event", "Fb_event",
            "Fs_event", "ap_event")
RECORD = CARRY_KEYS + OBS_KEYS

#: Everything a run can record at each grid point (see :func:`simulate_system`).
SERIES = ("z0", "v0", "zp", "vp", "zn", "a0", "ap", "jerk", "vn", "Fb", "dFb", "Fs", "dFs", "contact", "weight", "branch", "zpl",
          "event", "zp_event", "vp_event", "Fb_event", "Fs_event", "ap_event")

#: The refined peaks: (observed value, its rate) in the record; a step with a switch records the largest value
#: inside it, on either side of the switch, as the value's name + "_event" (see :func:`_event_peaks`).
PEAKS = (("zp", "vp"), ("vp", "ap"), ("Fb", "dFb"), ("Fs", "dFs"), ("ap", "jerk"))

#: The positions in the record, which a drop's series give from the plate's rest position at its start.
DISPLACEMENTS = ("z0", "zp", "zn", "zpl", "zp_event")


@pytree_dataclass
class Options:
    """How to solve (all static: they fix array shapes and the compiled program).

    dt [s]: fixed step (default 1e-5 s; docs/accuracy.md shows the error against dt).
    duration [s]: length of each drop's record after its first impact.
    drops: number of drops in a row; the soil's plastic state carries from drop to drop.
    switching: "masked" (exact branch choice, switches located inside the step) or "smooth".
    smooth_width [s]: width of the logistic contact weight in "smooth" mode (default 2 dt).
    catch: catch the weight after its first rebound (no re-contact), as operators do.
    squarings: scaling-and-squaring depth of the propagators (handles stiff near-field nodes).
    """

    dt: float = static_field(default=1e-5)
    duration: float = static_field(default=0.06)
    drops: int = static_field(default=1)
    switching: str = static_field(default="masked")
    smooth_width: float | None = static_field(default=None)
    catch: bool = static_field(default=False)
    squarings: int = static_field(default=12)

    def __post_init__(self):
        check("simulation.dt", self.dt, gt=0, le=1e-3, unit="s")
        check("simulation.duration", self.duration, gt=0, le=10.0, unit="s")
        for name in ("dt", "duration"):  # static: they set the number of steps, one value for a whole vmap
            if np.ndim(getattr(self, name)) != 0:
                raise ParameterError(f"simulation.{name}", f"must be one number (a static option), got an array of "
                                     f"shape {np.shape(getattr(self, name))}")
        if isinstance(self.drops, bool) or not isinstance(self.drops, (int, np.integer)) or not 1 <= self.drops <= 1000:
            raise ParameterError("simulation.drops", f"must be an integer in [1, 1000], got {self.drops!r}")
        if self.switching not in SWITCHING:
            raise ParameterError("simulation.switching", f"must be one of {', '.join(SWITCHING)}, got {self.switching!r}")
        if self.smooth_width is not None:
            check("simulation.smooth_width", self.smooth_width, gt=0, le=1e-3, unit="s")
        if not isinstance(self.catch, (bool, np.bool_)):
            raise ParameterError("simulation.catch", f"must be true or false, got {self.catch!r}")
        if isinstance(self.squarings, bool) or not isinstance(self.squarings, (int, np.integer)) or not 0 <= self.squarings <= 40:
            raise ParameterError("simulation.squarings", f"must be an integer in [0, 40], got {self.squarings!r}")
        if self.duration / self.dt > 5e6:
            raise ParameterError("simulation.duration", f"duration / dt must be <= 5e6 steps, got {self.duration / self.dt:.3g}")
        if self.duration / self.dt < 10:
            raise ParameterError("simulation.dt", f"must be <= duration / 10 = {self.duration / 10:g} s, got {self.dt:g}")

    @property
    def n_steps(self) -> int:
        """Steps per drop, round(duration / dt)."""
        return int(round(self.duration / self.dt))

    @property
    def width(self) -> float:
        """The smooth-switching width [s]."""
        return self.smooth_width if self.smooth_width is not None else 2.0 * self.dt

    def replace(self, **changes) -> "Options":
        return dataclasses.replace(self, **changes)


# ----------------------------------------------------------------------------------------------------------
# propagators (once per run)

TAYLOR_ORDER = 12


def expm_fixed(Abar, h, squarings: int):
    """exp(Abar h) by a Taylor series of order 12 at h / 2^squarings, then squaring (fixed cost).

    The squaring works on E = exp(X) - I, E <- 2 E + E E, so that the small increments are not lost
    against the identity (round-off then stays near machine precision instead of growing with the
    number of squarings). For many matrices at once see :func:`expm_lanes`.
    """
    X = Abar * (h / 2.0**squarings)
    eye = jnp.broadcast_to(jnp.eye(Abar.shape[-1], dtype=X.dtype), X.shape)
    P = eye
    for kk in range(TAYLOR_ORDER, 1, -1):  # (exp(X) - I) X^-1 = I + X/2! + X^2/3! + ..., from the highest order down
        P = eye + (X @ P) / kk
    E = X @ P
    for _ in range(squarings):
        E = 2.0 * E + E @ E
    return eye + E


def _matmul_lanes(A, B):
    """Products of the (n, n) matrices A[..., l] B[..., l] of every lane l, (n, n, L) arrays: a sum of n
    broadcast products, elementwise along the lanes."""
    C = A[:, :1] * B[:1]
    for k in range(1, A.shape[1]):
        C = C + A[:, k:k + 1] * B[k:k + 1]
    return C


def expm_lanes(Abar, h, squarings: int, rows: int | None = None):
    """:func:`expm_fixed` of L matrices at once, laid out (n, n, L) (the matrices' lane axis last).

    The same series and squaring, with each product written as elementwise multiply-adds along the lanes
    (:func:`_matmul_lanes`), so that XLA vectorises them over the samples: its CPU backend runs a batched
    product of 7 x 7 matrices matrix by matrix, which made the propagators of a Monte Carlo block cost about
    as much as 200 of its time steps (docs/performance.md). The passes are ``fori_loop`` s, each compiled as
    one function. Equal to :func:`expm_fixed` to round-off (the products' terms are added in another order).

    ``rows``: where only the first ``rows`` rows of Abar can be nonzero (the augmented system: the constant
    and the plastic offset have zero rates), only those rows are computed and returned, (rows, n, L). With
    Abar = [[A, B], [0, 0]] every power keeps that form, so the series P = [[Pa, Pb], [0, I]] and E =
    exp(X) - I = [[Ea, Eb], [0, 0]] need only their top rows, and a product with X or E is the top block
    (rows x rows) times the top rows, plus B where the factor on the right is P. That is 5 x 5 x 7 instead of
    7 x 7 x 7 multiply-adds for the standard model, and the same sums in the same order (the omitted terms
    are exact zeros), so the result equals the top rows of the full computation bit for bit.
    """
    n = Abar.shape[0]
    r = n if rows is None else rows
    X = Abar[:r] * (h / 2.0**squarings)
    Xa = X[:, :r]
    Xb = jnp.concatenate([jnp.zeros_like(X[:, :r]), X[:, r:]], axis=1)  # [0 | B]: the series' last columns
    eye = jnp.broadcast_to(jnp.eye(r, n, dtype=X.dtype)[:, :, None], X.shape)

    def times_p(P):  # X @ [[Pa, Pb], [0, I]], top rows
        return _matmul_lanes(Xa, P) + Xb if r < n else _matmul_lanes(X, P)

    P = jax.lax.fori_loop(0, TAYLOR_ORDER - 1, lambda i, P: eye + times_p(P) / (TAYLOR_ORDER - i), eye)
    E = jax.lax.fori_loop(0, squarings, lambda i, E: 2.0 * E + _matmul_lanes(E[:, :r], E), times_p(P))
    return eye + E


def _modes():
    return ((0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0))  # (contact, branch), index 2 contact + branch


def _mode_index(contact, branch):
    """Index into :func:`_modes` (and into each tuple of :func:`split_tables`) of the mode (contact, branch),
    with the thresholds of :func:`_coefficients`."""
    return 2 * (contact > 0.5).astype(jnp.int32) + (branch > 0.5).astype(jnp.int32)


def propagators(system: System, options: Options):
    """Phi for the four modes, as a (4, 5, 7) array (the rows of the constant and zpl are trivial)."""
    return jnp.stack(
        [expm_fixed(mode_matrix(system, c, b), options.dt, options.squarings)[:N_STATE] for c, b in _modes()]
    )


def propagators_many(system: System, options: Options):
    """:func:`propagators` of a batch of systems (leaves of shape (B,)), as a (B, 4, 5, 7) array, computed
    with :func:`expm_lanes`."""
    mats = jnp.stack([jax.vmap(lambda s: mode_matrix(s, c, b))(system) for c, b in _modes()])  # (4, B, 7, 7)
    lanes = jnp.moveaxis(mats, 1, -1)  # (4, 7, 7, B)
    tables = jnp.stack([expm_lanes(lanes[m], options.dt, options.squarings, rows=N_STATE) for m in range(len(mats))])
    return jnp.moveaxis(tables, -1, 0)


def propagators_many_shape(batch: int) -> tuple:
    """The shape of :func:`propagators_many` of ``batch`` systems, known without tracing it."""
    return (batch, len(_modes()), N_STATE, N_AUG)


def _pattern(system: System, driven: bool = False) -> np.ndarray:
    """Static (5, 7) mask ((5, 9) for the load-driven mode) of the propagator entries that can be nonzero
    in any mode, for this model type."""
    return _pattern_for(system.nearfield, system.rigid, driven)


@lru_cache(maxsize=None)
def _pattern_for(nearfield: bool, rigid: bool, driven: bool = False) -> np.ndarray:
    with jax.ensure_compile_time_eval():
        return _reachable(nearfield, rigid, driven)


def _reachable(nearfield: bool, rigid: bool, driven: bool = False) -> np.ndarray:
    probe = System(
        m=10.0, M=20.0, k=3e5, c=100.0, z0pre=0.001, v1=3.0, K_l=2e7, K_u=3e7, C_l=3e4, C_u=4e4, K_p=5e7,
        nearfield=nearfield, rigid=rigid,
    )
    n = N_DRIVEN if driven else N_AUG
    reach = np.zeros((N_STATE, n), bool)
    for A in np.abs(numeric_mode_matrices(probe, driven)) > 0:
        R = np.eye(n, dtype=bool) | A
        for _ in range(n):
            R = R | ((R.astype(int) @ A.astype(int)) > 0)
        reach |= R[:N_STATE]
    return reach


def numeric_mode_matrices(system: System, driven: bool = False) -> np.ndarray:
    """The four mode matrices of a system with concrete scalar leaves, (4, 7, 7) in the order of ``_modes``
    ((4, 9, 9) for the load-driven mode: loading, unloading, loading, unloading).

    Read off column by column from the (linear) fields in plain numpy floats, the same equations as
    :func:`~lfwd_jax.system.mode_matrix`: no JAX operation, so nothing is compiled (jitted, the read-off cost
    about half a second of compilation in every process that checks its inputs). Raises for abstract
    (traced) or non-scalar leaves.
    """
    s = jax.tree.map(lambda x: float(np.asarray(x)), system)
    n = N_DRIVEN if driven else N_AUG
    fields = [driven_mode_field(s, b) for _, b in _modes()] if driven else [mode_field(s, c, b) for c, b in _modes()]
    return np.asarray([linear_matrix(f, n, np) for f in fields], dtype=float)


def split_tables(tables, pattern):
    """The nonzero propagator entries as separate scalars, {(i, j): (flight_l, flight_u, contact_l,
    contact_u)}: split once outside the scan, so the step does no slicing. ``tables`` is (..., 4, 5, 7)."""
    rows, cols = pattern.shape
    return {(i, j): tuple(tables[..., m, i, j] for m in range(4)) for i in range(rows) for j in range(cols) if pattern[i, j]}


def _coefficients(split, contact, branch):
    """Entries of Phi for the mode (contact, branch), selected elementwise (no gather)."""
    unload, touch = branch > 0.5, contact > 0.5
    return {
        key: jnp.where(touch, jnp.where(unload, t[3], t[2]), jnp.where(unload, t[1], t[0]))
        for key, t in split.items()
    }


def _propagate(coef, y):
    """y -> Phi y with the selected coefficients (y is a tuple of 7 scalars, or 9 in the load-driven mode;
    the entries after the first five ride along unchanged)."""
    new = []
    for i in range(N_STATE):
        acc = 0.0
        for j in range(len(y)):
            if (i, j) in coef:
                acc = acc + coef[i, j] * y[j]
        new.append(acc)
    return tuple(new) + tuple(y[N_STATE:])


# ----------------------------------------------------------------------------------------------------------
# switching


def _located(hit, s0, d0, s1, d1):
    """Event fraction theta for a switching function that crossed below 0 in the step (``hit``).

    theta = 0 when it was already <= 0 at the start (an event carried over from the previous step). The
    inputs of the root are replaced by harmless values where they are not used ("double where"), so that
    no 0/0 enters reverse-mode gradients.
    """
    valid = hit & (s0 > 0)
    th = hermite_root(jnp.where(valid, s0, 1.0), jnp.where(valid, d0, 0.0), jnp.where(valid, s1, -1.0), jnp.where(valid, d1, 0.0))
    return jnp.where(valid, th, 0.0)


def _relax(s: System, delta, tau):
    """Buffer compression after tau [s] of free relaxation, k e + c de/dt = 0, down to the stop z0pre."""
    c_safe = jnp.where(s.c > 0, s.c, 1.0)
    decay = jnp.where(s.c > 0, jnp.exp(-s.k * tau / c_safe), 0.0)
    return jnp.maximum(s.z0pre, delta * decay)


def _relax_rate(s: System, delta):
    c_safe = jnp.where(s.c > 0, s.c, 1.0)
    return jnp.where(delta > s.z0pre, -s.k / c_safe * delta, 0.0)


def _kept_rates(d, one):
    """:func:`_keep` for the rates of :func:`_rates`: only the buffer force and its rate, the cheap sums that
    many expressions share. The others need no division: the accelerations and the node's velocity end in a
    division already (which XLA does not duplicate either), the rest are the state's own entries (dz0 = v0,
    dzp = vp) or a product or two (the near field's force). Each division costs about as much as 16
    multiply-adds; keeping all ten entries made the Monte Carlo time loop about 7 % slower (docs/performance.md)."""
    return {k: (v / one if k in ("Fb", "dFb") else v) for k, v in d.items()}


def _rates(s: System, y, contact, branch, force=None):
    """Vector field at y plus the quantities the switching functions need (``force``: load-driven mode)."""
    z0, v0, zp, vp, zn, _, zpl = y[:N_AUG]
    d = vector_field(s, z0, v0, zp, vp, zn, zpl, contact, branch, force=force)
    d["an"] = node_acceleration(s, vp, d["dzn"], d["dvp"], branch)
    if force is None:
        d["dFb"] = s.k * (v0 - vp) + s.c * (d["dv0"] - d["dvp"])  # rate of the buffer force in contact
        d["dFs"] = soil_force_rate(s, vp, d["dzn"], d["dvp"], branch, d["dFb"])  # rigid: dFb (x weight in _record)
    return d


def _reversal_function(d, branch):
    """(value, rate) of the saw-tooth switching function (eqs 5-7): the node velocity, signed so that it is
    >= 0 on the current branch (loading: dzn/dt >= 0; unloading: <= 0) and crosses 0 at the reversal."""
    sign = 1.0 - 2.0 * branch
    return sign * d["dzn"], sign * d["an"]


def _switching(s: System, y, d, branch, delta):
    """(value, rate) of the switching functions: force (eq 16), stop (eq 17), gap (re-contact), reversal."""
    z0, v0, zp, vp = y[0], y[1], y[2], y[3]
    force = (s.k * (z0 - zp) + s.c * (v0 - vp), d["dFb"])
    stop = (z0 - zp - s.z0pre, v0 - vp)
    gap = (zp + delta - z0, vp + _relax_rate(s, delta) - v0)
    return force, stop, gap, _reversal_function(d, branch)


# ----------------------------------------------------------------------------------------------------------
# one step


def _keep(tree, one):
    """Materialise intermediate results that many later expressions share.

    XLA's CPU fusion duplicates cheap elementwise producers into every consumer, which re-runs the whole
    step many times over (measured: ~25,000 fused operations per step instead of ~1,500). Dividing by the
    state's constant 1 is exact and counts as expensive for XLA, so the value is computed once and stored.
    """
    return jax.tree.map(lambda x: x / one, tree)


def _observed(s: System, y, d, weight):
    """(value, rate) of each of PEAKS at a state y with the rates d (of :func:`_rates`) and contact weight."""
    dFs = weight * d["dFs"] if s.rigid else d["dFs"]  # rigid ground: the soil force is the buffer force
    dFb = weight * d["dFb"]
    jerk = 0.0 * dFb if s.rigid else (dFb - dFs) / s.M  # d/dt of ap = (Fb - Fs) / M (eq 14; near field eq 22)
    return ((y[2], y[3]), (y[3], d["dvp"]), (d["Fb"], dFb), (d["Fs"], dFs), (d["dvp"], jerk))


def _record(s: System, y, contact, branch, delta, nsep, t_sep, t_switch, event, weight, peaks=None, d=None):
    """The packed record of one grid point: carried state followed by what is observed there.

    ``weight`` is the contact weight the forces are computed with (the contact flag itself when masked).
    ``peaks``: for each of PEAKS the largest value inside the step that ends here when a switch falls in it
    (:func:`_event_peaks`); default, and where there is none: the value at this grid point. ``d``: the rates
    at y when the caller has them.
    """
    d = _kept_rates(_rates(s, y, weight, branch), jax.lax.stop_gradient(y[5])) if d is None else d
    here = _observed(s, y, d, weight)
    peaks = tuple(v for v, _ in here) if peaks is None else peaks
    obs = dict(a0=d["dv0"], ap=d["dvp"], jerk=here[4][1], vn=d["dzn"], Fb=d["Fb"], dFb=here[2][1], Fs=d["Fs"],
               dFs=here[3][1], event=event, weight=weight)
    obs.update({f"{name}_event": p for (name, _), p in zip(PEAKS, peaks)})
    values = tuple(y) + (contact, branch, delta, nsep, t_sep, t_switch) + tuple(obs[k] for k in OBS_KEYS)
    return tuple(jnp.asarray(v, jnp.float64) for v in values)


def _event_peaks(start, event_old, event_new, end, theta, dt, contact, contact_new):
    """The largest value of each of PEAKS inside a step with a switch at the fraction theta: the cubic
    Hermite maxima on [0, theta] (old mode: ``start`` and ``event_old``) and on [theta, 1] (new mode:
    ``event_new`` and ``end``), and the values at the switch on both sides (each argument: the
    :func:`_observed` pairs there).

    The rates of vp, Fb and Fs jump at a switch (the plate acceleration at an uplift at the stop, eq 17),
    so one cubic across the step misses a peak near it: a random sweep found s_max 1.6e-4 low at dt = 2e-4 s
    where the plate turned 0.03 ms after an uplift at the stop, in the same step. The buffer force counts
    only on the sides in contact.
    """
    q = range(len(PEAKS))
    h_left, h_right = theta * dt, (1.0 - theta) * dt
    # the eight cubics as one stacked array (left sides, then right sides): one Newton iteration in the program
    x0 = jnp.stack([start[i][0] for i in q] + [event_new[i][0] for i in q])
    d0 = jnp.stack([start[i][1] * h_left for i in q] + [event_new[i][1] * h_right for i in q])
    x1 = jnp.stack([event_old[i][0] for i in q] + [end[i][0] for i in q])
    d1 = jnp.stack([event_old[i][1] * h_left for i in q] + [end[i][1] * h_right for i in q])
    inner = jnp.maximum(jnp.maximum(hermite_interior_max(x0, d0, x1, d1, iterations=2), x0), x1)  # and the ends
    peaks = []
    for i in q:
        left, right = inner[i], inner[len(PEAKS) + i]
        if i == 2:  # the buffer force: only where the weight is on the buffer
            left = jnp.where(contact > 0.5, left, -jnp.inf)
            right = jnp.where(contact_new > 0.5, right, -jnp.inf)
        peaks.append(jnp.maximum(jnp.maximum(left, right), end[i][0]))
    return tuple(peaks)


def _unpack(r):
    y = tuple(r[i] for i in range(N_AUG))
    return (y,) + tuple(r[N_AUG + i] for i in range(6))


def _impulse_on_weight(y, i1, i2, m):
    """Rigid ground: a buffer-force impulse i1 [N s] with first moment i2 [N s^2] on the weight alone (up),
    which is free in flight and whose plate does not move."""
    z0, v0 = y[0], y[1]
    return (z0 - i2 / m, v0 - i1 / m) + tuple(y[2:])


#: The tail's force as u(s) = c0 + c1 s + c2 s^2 / 2 (s from the switch) from its moments
#: m_k = int_0^tau u(s) (tau - s)^k ds: (c0, c1 tau, c2 tau^2) = _MOMENTS_INV (m_k / tau^(k+1)) (see _node_tail).
_MOMENTS_INV = tuple(map(tuple, np.linalg.inv(np.array([[1.0, 1 / 2, 1 / 6], [1 / 2, 1 / 6, 1 / 24], [1 / 3, 1 / 12, 1 / 60]]))))


def _phis(x, kmax: int):
    """[phi_0(x), ..., phi_kmax(x)] with phi_k(x) = (e^x - sum_{j<k} x^j / j!) / x^k = sum_{j>=0} x^j / (j + k)!,
    for x <= 0 of any size: for |x| < 1 the series of phi_kmax (16 terms) and the stable downward
    recurrence phi_k = x phi_(k+1) + 1/k!, else the closed form upward from phi_0 = e^x (which loses at most
    a factor kmax! to cancellation there).

    With them, int_0^t e^{-a (t - s)} s^j / j! ds = t^(j+1) phi_(j+1)(-a t): the exact response of a
    first-order lag (the massless node) to a polynomial input."""
    small = jnp.abs(x) < 1.0
    xl = jnp.where(small, -1.0, x)  # the closed form only where |x| >= 1 ("double where")
    inv = 1.0 / xl  # one division for the kmax steps (a vector division costs about 16 multiply-adds)
    up = [jnp.exp(xl)]
    for k in range(kmax):
        up.append((up[-1] - 1.0 / math.factorial(k)) * inv)
    down = 0.0 * x + 1.0 / math.factorial(15 + kmax)
    for j in range(14, -1, -1):
        down = down * x + 1.0 / math.factorial(j + kmax)
    downs = [down]
    for k in range(kmax - 1, -1, -1):
        downs.insert(0, x * downs[0] + 1.0 / math.factorial(k))
    return [jnp.where(small, d, u) for d, u in zip(downs, up)]


def _node_tail(rate, tau, u0, u1, u2):
    """The massless node's response to a force on the plate over the tail tau [s]: ``(e_n(tau), int_0^tau
    e_n)`` per unit K_p / (C_i M).

    The node obeys C_i de_n/dt = K_p (e_p - e_n) - K_i e_n, rate = (K_p + K_i) / C_i, driven by the plate's
    position error e_p(t) = int_0^t u(s) (t - s) ds / M. With u(s) = c0 + c1 s + c2 s^2 / 2, the quadratic
    with the moments u_k = int u(s) (tau - s)^k ds (k = 0, 1, 2), e_p is a sum of powers s^(j+2) / (j+2)!
    and the lag turns each into tau^(j+3) phi_(j+3)(-rate tau) (:func:`_phis`): e_n(tau) = tau^3 (c0 phi_3
    + c1 tau phi_4 + c2 tau^2 phi_5), and its integral the same with phi_4 ... phi_6 and tau^4. Exact in the
    node's rate: rate tau may be large, since a stiff near field is resolved by the propagators, not by dt.
    """
    t_safe = jnp.where(tau > 0, tau, 1.0)
    inv = 1.0 / t_safe
    mu = (u0 * inv, u1 * inv**2, u2 * inv**3)
    c = [sum(h * m for h, m in zip(row, mu)) for row in _MOMENTS_INV]  # c0, c1 tau, c2 tau^2
    phi = _phis(-rate * t_safe, 6)
    e_n = t_safe**3 * (c[0] * phi[3] + c[1] * phi[4] + c[2] * phi[5])
    int_e = t_safe**4 * (c[0] * phi[4] + c[1] * phi[5] + c[2] * phi[6])
    keep = tau > 0
    return jnp.where(keep, e_n, 0.0), jnp.where(keep, int_e, 0.0)


def _impulse_response(s: System, y, u0, u1, u2, contact_after, branch, tau):
    """Correct the end of a step for a buffer force that the old mode applied over the tail tau [s] of the
    step (uplift) or omitted there (re-contact): ``u0, u1, u2`` are the moments int u(s) (tau - s)^k ds of
    the signed force u (weight up, plate down) that the new mode adds, k = 0, 1, 2.

    The state's error obeys e' = A e + B u over the tail, A the linear part of the new mode's field (its
    vector field with the constant and the offset set to 0), so e(tau) = B u0 + A B u1 + A^2 B u2 / 2 + O(tau^4
    u). The first two terms are the impulse and its first moment on free masses plus the buffer's damping
    (re-contact) and the cone's dashpot on the plate; the third adds the springs (a random sweep found the
    first-order form 3.3e-4 off in s_max at dt = 1e-4 s after an uplift at the stop: tests/test_sweep_cases.py).

    With near field the weight and plate take the same series, but the massless node does not: its rate
    (K_p + K_i) / C_i is not bounded by the resolution check, so rate tau may be large and its Taylor terms
    diverge. The node's error is taken exact in that rate to first order in the plate's (:func:`_node_tail`),
    and its pull K_p e_n on the plate is added to the plate velocity. (A second sweep found the first-order
    form, which stopped after A B u1, 1.6e-4 off in s_max at dt = 2e-4 s after an uplift at the stop.)
    """
    if s.rigid:
        return _impulse_on_weight(y, u0, u1, s.m)

    def linear(x):  # A x for a perturbation x of (z0, v0, zp, vp, zn)
        d = vector_field(s, x[0], x[1], x[2], x[3], x[4], 0.0, contact_after, branch, one=0.0)
        return (d["dz0"], d["dv0"], d["dzp"], d["dvp"], d["dzn"])

    zero = 0.0 * u0
    b = (zero, -1.0 / s.m + zero, zero, 1.0 / s.M + zero, zero)
    ab = linear(b)  # its node entry is 0: the node moves with the plate's position, not its velocity
    a2b = linear(ab)
    e = [b[i] * u0 + ab[i] * u1 + 0.5 * a2b[i] * u2 for i in range(N_STATE)]
    if s.nearfield:
        C = s.C(branch)
        e_n, int_e = _node_tail((s.K_p + s.K(branch)) / C, tau, u0, u1, u2)
        e[4] = s.K_p / (C * s.M) * e_n  # replaces the Taylor term K_p / (C M) u2 / 2 (its limit rate tau -> 0)
        e[3] = e[3] + s.K_p**2 / (C * s.M**2) * int_e  # the node's pull on the plate, K_p int e_n / M
    return tuple(a + d for a, d in zip(y[:N_STATE], e)) + tuple(y[N_STATE:])


def _reversal_tail(s: System, y_end, yt, d_t, contact, branch, zpl_new, T):
    """Correct the end of a step whose last T seconds ran on the old saw-tooth branch.

    Near field: the massless node obeys C_i dzn/dt = K_p (zp - zn) - K_i (zn - zpl) (A11.2). Over T it is
    solved exactly in both branches from its position at the reversal, with the plate moving as a quadratic
    in time; the difference is added to the old branch's end (exact), and the plate gets the difference of
    the node's pull K_p (zn_new - zn_old) (a random sweep found the plate velocity 1.1e-4 m/s off after a
    reversal at dt = 2e-4 s without it, and the permanent set 2.5e-4).
    Cone on the plate: the plate's velocity and displacement get the integral of the force difference
    (K_new - K_old)(zp - z_y) + (C_new - C_old) vp, with vp = ap t after the turning point.
    """
    z0, v0, zp, vp, zn, one = y_end[:6]
    b_new = 1.0 - branch
    if s.rigid:
        return y_end[:6]
    if s.nearfield:
        # the node in either branch from the reversal on, the plate moving as zp_t + vp_t t + ap_t t^2 / 2: its
        # position, integral and double integral at T (powers of T times phi_k, see _phis)
        def node(b, zpl_b):
            K, inv_C = s.K(b), 1.0 / s.C(b)
            phi = _phis(-(s.K_p + K) * inv_C * T, 5)
            beta = ((s.K_p * yt[2] + K * zpl_b) * inv_C, s.K_p * yt[3] * inv_C, s.K_p * d_t["dvp"] * inv_C)
            return [yt[4] * T**q * phi[q] + sum(bj * T ** (j + 1 + q) * phi[j + 1 + q] for j, bj in enumerate(beta))
                    for q in range(3)]  # position, integral and double integral at T

        d = [a - b for a, b in zip(node(b_new, zpl_new), node(branch, y_end[6]))]
        # the old branch's node is y_end's (exact); the new one differs by d[0], and pulls the plate with
        # K_p d: its velocity by K_p int d / M, its position by K_p int int d / M
        pull = s.K_p / s.M
        return (z0, v0, zp + pull * d[2], vp + pull * d[1], zn + d[0], one)
    dK = s.K(b_new) - s.K(branch)
    dC = s.C(b_new) - s.C(branch)
    ap = d_t["dvp"]
    dv = -(dC * ap * T**2 / 2 + dK * ap * T**3 / 6) / s.M
    dz = -(dC * ap * T**3 / 6 + dK * ap * T**4 / 24) / s.M
    return (z0, v0, zp + dz, vp + dv, zn + dz, one)


#: 3-point Gauss-Legendre nodes and weights on [0, 1]: exact for polynomials of degree 5, a cubic force times
#: the quadratic (tau - s)^2 of :func:`_late_moments`
_GAUSS3_X = tuple(0.5 * (1.0 + x) for x in np.polynomial.legendre.leggauss(3)[0])
_GAUSS3_W = tuple(0.5 * w for w in np.polynomial.legendre.leggauss(3)[1])


def _late_moments(force, tau, back, dt):
    """Moments int F(s) (tau - s)^k ds over s in [-back, 0], k = 0, 1, 2, of the force F [N] in the ``back``
    seconds before the start of a tail of ``tau`` [s]: what a switch carried over from the previous step adds
    to the tail's moments (:func:`_step`). ``force = (F0, F0', F1, F1')``: values and rates [N, N/s] at both
    ends of the step of length ``dt`` [s], whose Hermite cubic continued to theta = s / dt in [-1, 0] is the
    force there (that tail ran in this step's mode). 3-point Gauss quadrature, exact for the cubic. (Until
    2026-12-24 the force was the line F0 + F0' s: a zero-force uplift carried 147 us back, where the force is
    curved, left the weight's velocity 1.5e-6 m/s off at dt = 2e-4 s, now 2e-9; tests/test_sweep_cases.py.)"""
    f0, r0, f1, r1 = force
    out = [0.0, 0.0, 0.0]
    for x, w in zip(_GAUSS3_X, _GAUSS3_W):
        s = -back * x
        f = hermite_value(s / dt, f0, r0 * dt, f1, r1 * dt)
        lever = tau - s
        out = [out[k] + w * back * f * lever**k for k in range(3)]
    return tuple(out)


def _state_at(theta, y, d0, y1, d1, dt):
    """(z0, v0, zp, vp, zn) at the fraction theta of a step: cubic Hermite in time from the values and
    rates (old mode) at both ends."""
    dkeys = ("dz0", "dv0", "dzp", "dvp", "dzn")
    return tuple(hermite_value(theta, y[i], d0[dkeys[i]] * dt, y1[i], d1[dkeys[i]] * dt) for i in range(N_STATE))


def _reversal(s: System, y_end, yt, d_t, contact, branch, zpl, tail):
    """The state (7 entries) at the end of a step with a saw-tooth reversal located at its state ``yt``,
    ``tail`` [s] before the end: eqs (6)/(7) give the new plastic offset from the node position at the
    reversal (force continuity, eq 5), and the last ``tail`` seconds are redone in the new branch
    (:func:`_reversal_tail`). ``d_t``: the rates at ``yt``; ``zpl``: the old branch's offset."""
    zpl_new = reversal_offset(s, branch, yt[4], zpl)
    return tuple(_reversal_tail(s, y_end, yt, d_t, contact, branch, zpl_new, tail)) + (zpl_new,)


def _time_to(value, rate):
    """Estimated time [s] until ``value`` (>= 0, falling at ``rate``) reaches 0; 1e6 s when not falling."""
    falling = rate < 0
    return jnp.where(falling, jnp.maximum(value, 0.0) / jnp.where(falling, -rate, 1.0), 1e6)


def _smooth_weight(s: System, options: Options, y, contact, delta, nsep, tau):
    """Contact weight of smooth switching at time ``tau`` [s] after the last located contact change.

    In contact it falls as a logistic of the estimated time to uplift (buffer force, eq 16, or the stop,
    eq 17) and rises after a re-contact as a logistic of the time since; in flight the mirror image. Both
    sides are 1/2 at the located event, so the buffer force is spread smoothly over ``smooth_width``
    around it. The impact at t = 0 is not smoothed.
    """
    z0, v0, zp, vp = y[0], y[1], y[2], y[3]
    width = options.width
    d = vector_field(s, *y[:5], y[6], 1.0, 0.0)
    force = s.k * (z0 - zp) + s.c * (v0 - vp)
    dforce = s.k * (v0 - vp) + s.c * (d["dv0"] - d["dvp"])
    t_up = jnp.minimum(_time_to(force, dforce), _time_to(z0 - zp - s.z0pre, v0 - vp))
    w_contact = jax.nn.sigmoid(tau / width) * jax.nn.sigmoid(t_up / width)
    t_touch = _time_to(zp + delta - z0, vp + _relax_rate(s, delta) - v0)
    approach = jax.nn.sigmoid(-t_touch / width)
    if options.catch:
        approach = jnp.where(nsep > 0.5, 0.0, approach)
    w_flight = jnp.minimum(jax.nn.sigmoid(-tau / width) + approach, 1.0)
    return jnp.where(contact > 0.5, w_contact, w_flight)


def _detect(s: System, options: Options, y, y1, contact, branch, delta, nsep):
    """The switching functions at both ends of a step taken in the mode (contact, branch), and which of them
    crossed in it: ``(d0, d1, delta1, sw0, sw1, hits)``, with the rates d0, d1 at both ends, the buffer
    compression delta1 at the end and ``hits`` the (force, stop, gap, reversal) flags."""
    one = jax.lax.stop_gradient(y[5])
    d0 = _kept_rates(_rates(s, y, contact, branch), one)
    d1 = _kept_rates(_rates(s, y1, contact, branch), one)
    in_contact = contact > 0.5
    delta0 = jnp.where(in_contact, y[0] - y[2], delta)
    delta1 = jnp.where(in_contact, y1[0] - y1[2], _relax(s, delta, options.dt))
    sw0 = _switching(s, y, d0, branch, delta0)
    sw1 = _switching(s, y1, d1, branch, delta1)
    can_recontact = jnp.logical_not(in_contact)
    if options.catch:
        can_recontact = can_recontact & (nsep < 0.5)
    active = (in_contact, in_contact, can_recontact, jnp.asarray(not s.rigid))
    hits = []
    for q, ((a0, _), (a1, _), act) in enumerate(zip(sw0, sw1, active)):
        if q == 2:  # the gap opens only at second order after a zero-force uplift: ignore round-off
            hits.append(act & (a1 < -GAP_TOL) & (a1 < a0))
        elif q == 3:  # the node velocity of a plate at rest flips sign at round-off: ignore it
            hits.append(act & (a1 < -REV_TOL))
        else:
            hits.append(act & (a1 < 0))
    return d0, d1, delta1, sw0, sw1, tuple(hits)


def _quiet_step(s: System, options: Options, coef, r):
    """The step of :func:`_step` for the case that no switch falls in it (masked switching only):
    ``(record, quiet)``. Where ``quiet`` is true the record is the one :func:`_step` returns, value for value
    (the same expressions); where it is false a switch crossed and :func:`_step` must be taken instead.
    ``coef``: the entries of Phi for the record's mode (what :func:`_coefficients` selects), kept by the caller."""
    y, contact, branch, delta, nsep, t_sep, t_switch = _unpack(r)
    one = jax.lax.stop_gradient(y[5])
    y1 = _keep(_propagate(coef, y)[:N_STATE], one) + tuple(y[N_STATE:])  # the constant and offset ride along
    _, _, delta1, _, _, hits = _detect(s, options, y, y1, contact, branch, delta, nsep)
    quiet = jnp.logical_not(hits[0] | hits[1] | hits[2] | hits[3])
    zero = 0.0 * contact
    return _record(s, y1, contact, branch, delta1, nsep, t_sep, t_switch, zero, contact), quiet


def _step(s: System, options: Options, split, r, n, y1=None):
    """One step of the scan (masked or smooth switching); returns the next record. ``y1``: the state at the
    end of the step in the current mode, where the caller has it (masked switching; ``split`` is then not
    used)."""
    y, contact, branch, delta, nsep, t_sep, t_switch = _unpack(r)
    dt = options.dt
    smooth = options.switching == "smooth"
    one = jax.lax.stop_gradient(y[5])  # exactly 1; no tangent, so _keep also materialises tangents
    if smooth:  # blend the contact and flight propagators with the contact weight at mid-step
        w = _keep(_smooth_weight(s, options, y, contact, delta, nsep, (n + 0.5) * dt - t_switch), one)
        yc = _propagate(_coefficients(split, 1.0, branch), y)
        yf = _propagate(_coefficients(split, 0.0, branch), y)
        y1 = _keep(tuple(w * a + (1.0 - w) * b for a, b in zip(yc, yf)), one)
    elif y1 is None:
        y1 = _keep(_propagate(_coefficients(split, contact, branch), y), one)
    d0, d1, delta1, sw0, sw1, hits = _detect(s, options, y, y1, contact, branch, delta, nsep)
    thetas = []
    for (a0, r0), (a1, r1), hit in zip(sw0, sw1, hits):
        th = _located(hit, a0, r0 * dt, a1, r1 * dt)
        thetas.append(_keep(jnp.where(hit, th, 2.0), one))
    th_force, th_stop, th_gap, th_rev = thetas
    theta = jnp.minimum(jnp.minimum(th_force, th_stop), jnp.minimum(th_gap, th_rev))
    any_hit = theta <= 1.0
    theta = jnp.minimum(theta, 1.0)
    is_force = any_hit & (th_force == theta)
    is_stop = any_hit & (th_stop == theta) & jnp.logical_not(is_force)
    is_uplift = is_force | is_stop
    is_gap = any_hit & (th_gap == theta) & jnp.logical_not(is_uplift)
    is_rev = any_hit & jnp.logical_not(is_uplift | is_gap)

    yt = _keep(_state_at(theta, y, d0, y1, d1, dt), one) + (y[5], y[6])
    tail = (1.0 - theta) * dt

    # an uplift or re-contact that crossed in the tail of the previous step, after another switch there, is
    # taken at theta = 0 here, ``back`` [s] after its crossing (at most one step). That tail ran in this
    # step's mode, so the switching function there is this step's cubic, extrapolated back: two Newton steps
    # on it from the linear estimate. The linear estimate alone put a zero-force uplift 2.4 us early (the
    # contact duration 2.1e-4 off at dt = 2e-4 s, where the weight left 24 us after the plate turned, 147 us
    # before the step's end; tests/test_sweep_cases.py).
    def carried(sw_start, sw_end, hit):
        (a0, r0), (a1, r1) = sw_start, sw_end
        late = hit & (a0 <= 0) & (r0 < 0)
        a0, r0, a1, r1 = (jnp.where(late, x, v) for x, v in zip((a0, r0, a1, r1), (0.0, -1.0, -1.0, -1.0)))
        th = -jnp.clip(a0 / r0, 0.0, dt) / dt
        for _ in range(2):
            p, dp = hermite_poly(th, a0, r0 * dt, a1, r1 * dt)
            falling = dp < 0
            th = jnp.clip(th - jnp.where(falling, p / jnp.where(falling, dp, -1.0), 0.0), -1.0, 0.0)
        return jnp.where(late, -th * dt, 0.0)

    back = jnp.where(is_force, carried(sw0[0], sw1[0], hits[0]),
                     jnp.where(is_stop, carried(sw0[1], sw1[1], hits[1]),
                               jnp.where(is_gap, carried(sw0[2], sw1[2], hits[2]), 0.0)))
    if smooth:  # the smooth weight spreads the force change: no impulse correction
        y_ev = y1
    else:
        # the buffer force over the tail (1 - theta) dt that the old mode applied (uplift) or omitted (re-contact):
        # its moments int u (tau - s)^k ds, k = 0, 1, 2, from the Hermite cubic of the contact force k (z0 - zp)
        # + c (v0 - vp) along the old mode's trajectory, which the step computed at both ends. The state's error
        # obeys e' = A_new e + (A_new - A_old) y_old, so the force is the one along the old mode's path also at a
        # re-contact (the flight's), not along the contact's: with the contact mode's rate of the force the
        # re-contact on a precompressed buffer, where the force jumps to k z0pre, put the weight's velocity
        # 1.2e-4 m/s off at dt = 2e-4 s (its damper's rate c (dv0 - dvp) differs by c Fb (1/m + 1/M)), the
        # permanent set 2e-4 (tests/test_sweep_cases.py)
        (f0, fr0), (f1, fr1) = sw0[0], sw1[0]
        m_c = hermite_tail_moments(theta, f0, fr0 * dt, f1, fr1 * dt, order=3)
        # a carried switch: the previous step's mode also ran over its last ``back`` seconds (the force it
        # applied or omitted there: this step's cubic of the force continued back, :func:`_late_moments`), so
        # the tail reaches back to the crossing. Without it an uplift at the stop taken late left the plate
        # the precompression force's impulse F_pre back: the permanent set 2e-4 off at dt = 1e-4 s, 3e-3 at
        # 2e-4 s, where the plate turned 7-15 us before the weight left (tests/test_sweep_cases.py).
        late = _late_moments((f0, fr0, f1, fr1), tail, back, dt)
        sign = jnp.where(is_uplift, -1.0, jnp.where(is_gap, 1.0, 0.0))
        u = _keep(tuple(sign * (mc * dt ** (k + 1) + lm) for k, (mc, lm) in enumerate(zip(m_c, late))), one)
        y_ev = _impulse_response(s, y1, *u, jnp.where(is_gap, 1.0, 0.0), branch, tail + back)
    d_t = _kept_rates(_rates(s, yt, contact, branch), one)
    # a landing that drives the node against its branch reverses it at once: the weight may land on a plate
    # at rest, whose node velocity is then of round-off size, or slowly decaying, and turns at the landing.
    # Left to the next step's reversal (at its start), the rest of this step ran on the old branch: after a
    # re-contact on a saw-tooth plate at rest the plate velocity was 1e-6 m/s off at dt = 1e-4 s, and each
    # later bounce amplified it (tests/test_sweep_cases.py). As tests/reference.py: the node's velocity
    # LANDING_PROBE_S after the landing, in the contact mode, decides.
    # To second order: with near field the node's acceleration follows the plate's velocity, which the landing
    # has not changed yet, so only the next term (the plate's acceleration through K_p) turns it.
    d_c = _kept_rates(_rates(s, yt, 1.0, branch), one)
    a_c, r_c = _reversal_function(d_c, branch)
    jerk_c = (d_c["dFb"] - d_c["dFs"]) / s.M if not s.rigid else 0.0 * a_c
    q_c = (1.0 - 2.0 * branch) * node_acceleration(s, d_c["dvp"], d_c["an"], jerk_c, branch)
    probe = LANDING_PROBE_S
    land_rev = is_gap & (a_c + probe * (r_c + 0.5 * probe * q_c) < 0) & jnp.asarray(not s.rigid)
    d_r = {k: jnp.where(is_gap, d_c[k], v) for k, v in d_t.items()}
    y_rev = _reversal(s, y_ev, yt, d_r, jnp.where(is_gap, 1.0, contact), branch, y[6], tail)
    y_ev = tuple(jnp.where(is_rev | land_rev, a, b) for a, b in zip(y_rev, y_ev[:7]))

    t_event = (n + theta) * dt - back  # a carried switch's time: at its crossing
    delta_sep = yt[0] - yt[2]
    contact_new = jnp.where(is_uplift, 0.0, jnp.where(is_gap, 1.0, contact))
    branch_new = jnp.where(is_rev | land_rev, 1.0 - branch, branch)
    delta_new = jnp.where(is_uplift, _relax(s, delta_sep, tail), delta1)
    nsep_new = nsep + is_uplift.astype(nsep.dtype)
    t_sep_new = jnp.where(is_uplift & (nsep < 0.5), t_event, t_sep)
    t_switch_new = jnp.where(is_uplift | is_gap, t_event, t_switch)
    y_new = _keep(tuple(jnp.where(any_hit, a, b) for a, b in zip(y_ev, y1)), one)
    code = {name: float(i) for i, name in enumerate(EVENTS)}
    event = jnp.where(is_force, code["uplift_force"], jnp.where(is_stop, code["uplift_stop"], code["none"]))
    event = jnp.where(is_gap, code["recontact"], jnp.where(is_rev, code["reversal"], event))
    if smooth:
        weight = _smooth_weight(s, options, y_new, contact_new, delta_new, nsep_new, (n + 1) * dt - t_switch_new)
    else:
        weight = contact_new
    d_end = _kept_rates(_rates(s, y_new, weight, branch_new), one)
    yt_new = tuple(yt[:6]) + (y_new[6],)  # the state at the switch with the new branch's offset
    d_tn = _kept_rates(_rates(s, yt_new, contact_new, branch_new), one)
    end = _observed(s, y_new, d_end, weight)
    inside = _keep(_event_peaks(_observed(s, y, d0, contact), _observed(s, yt, d_t, contact),
                          _observed(s, yt_new, d_tn, contact_new), end, theta, dt, contact, contact_new), one)
    peaks = tuple(jnp.where(any_hit, p, x) for p, (x, _) in zip(inside, end))
    return _record(s, y_new, contact_new, branch_new, delta_new, nsep_new, t_sep_new, t_switch_new, event, weight,
                   peaks, d_end)


# ----------------------------------------------------------------------------------------------------------
# drops


def _initial(s: System, zp0, zpl0, branch0):
    """Record at a drop's first impact (t = 0): weight on the top plate at v1, plate at rest at zp0."""
    zero = 0.0 * zp0
    y = (zp0 + s.z0pre, s.v1 + zero, zp0, zero, zp0, 1.0 + zero, zpl0)
    return _record(s, y, 1.0 + zero, branch0 + zero, s.z0pre + zero, zero, jnp.nan + zero, -1e6 + zero, zero, 1.0 + zero)


def _run_drop(s: System, options: Options, split, zp0, zpl0, branch0, keep):
    """One drop: (final record, series) as dicts; series holds (n_steps + 1,) arrays for ``keep``."""
    return _scan_from(s, options, split, _initial(s, zp0, zpl0, branch0), keep)


def _scan_from(s: System, options: Options, split, r0, keep):
    """``options.n_steps`` steps from the record r0: (final record, series) as dicts.

    The scan emits (part of) the record it was given, not the one it computes: XLA's CPU fusion would
    otherwise recompute the step once for the carry and once more for the output.
    """
    idx = [RECORD.index(k) for k in keep]
    # every leaf of the carry as batched / tangent-carrying as the plate (the device's values) and a
    # propagator entry (the soil's) together, so that vmap and jvp trace the step once
    r0 = _like(r0, jnp.where(True, r0[RECORD.index("zp")], next(iter(split.values()))[0]))

    def body(r, n):
        return _step(s, options, split, r, n), tuple(r[i] for i in idx)

    last, records = jax.lax.scan(body, r0, jnp.arange(options.n_steps))
    series = {k: jnp.concatenate([a, last[i][None]]) for k, a, i in zip(keep, records, idx)}
    return dict(zip(RECORD, last)), series


def _like(tree, anchor):
    """``tree`` with every leaf batched (under ``vmap``) and carrying a tangent (under ``jvp``) wherever
    ``anchor`` does; the values are unchanged (a select with a constant true predicate).

    The batching and forward-mode rules of ``lax.scan`` find the carry's batched and nonzero-tangent leaves
    by a fixpoint, tracing the whole step again each time a step's output promotes a leaf that its input
    lacked (the contact flag, the branch, ... start as constants). A carry that starts uniform needs one
    trace: the fit's first trace of its simulations took 14-16 s, mostly in these repeats (6 s now), and a
    ``jacfwd`` of a plain run 2.5 s (1.2 s)."""
    return jax.tree.map(lambda x: jnp.where(True, x, anchor), tree)


def simulate_shifted(system: System, options: Options, tau, keep: tuple = ("ap",)):
    """One drop sampled at t = tau + j dt after its first impact, j = 0 .. n_steps (for fitting records).

    A record's samples fall at an arbitrary fraction of a step after the impact. The first tau seconds
    (0 <= tau, shorter than the first contact's loading phase: no switch may fall in it) are propagated
    exactly in the contact-loading mode with exp(Abar tau), differentiably in tau; the scan then runs on
    the grid as usual. Returns a dict of (n_steps + 1,) arrays for ``keep``.
    """
    keep = tuple(keep)
    split = split_tables(propagators(system, options), _pattern(system))
    zero = 0.0 * system.m
    y0 = _unpack(_initial(system, zero, zero, zero))[0]
    phi = expm_fixed(mode_matrix(system, 1.0, 0.0), tau, options.squarings)
    y = tuple(sum(phi[i, j] * y0[j] for j in range(N_AUG)) for i in range(N_STATE)) + tuple(y0[N_STATE:])
    r0 = _record(system, y, 1.0 + zero, zero, y[0] - y[2], zero, jnp.nan + zero, -1e6 + zero, zero, 1.0 + zero)
    _, series = _scan_from(system, options, split, r0, keep)
    return series


def _drops(system: System, options: Options, one_drop, tables=None):
    """Scan ``one_drop(split, zp0, zpl0, branch0) -> (last_record_dict, out)`` over ``options.drops`` drops.

    Between drops the system settles at zero soil force (plate and node at the final plastic offset), and
    the weight is lifted and dropped again onto the loading branch. Returns the stacked ``(out, info)``.
    ``tables``: the propagators when they are computed by the caller (batched systems).
    """
    tables = propagators(system, options) if tables is None else tables
    split = split_tables(tables, _pattern(system))

    def drop(c, _):
        zp0, zpl0, branch0 = c
        last, out = one_drop(split, zp0, zpl0, branch0)
        zpl_end = last["zpl"]
        info = dict(
            t_first_uplift=last["t_sep"],
            n_uplifts=last["nsep"],
            rest_position=zp0,
            permanent_set=zpl_end - zp0,
        )
        # the next drop starts on the loading branch: at the rest position zn = zpl the reversal to loading
        # keeps the offset (eq 7 with z_y = z_u^pl gives z_l^pl = z_u^pl), so this is the same soil state, and
        # the next drop does not depend on the branch that round-off chose at the end of this record
        return (zpl_end, zpl_end, 0.0 * zpl_end), (out, info)

    zero = 0.0 * system.m
    _, (out, info) = jax.lax.scan(drop, (zero, zero, zero), None, length=options.drops)
    return out, info


def simulate_system(system: System, options: Options, keep: tuple = SERIES):
    """Run ``options.drops`` drops and return ``(series, info)``.

    series: dict of (drops, n_steps + 1) arrays for the names in ``keep`` (see ``SERIES``): displacements
    z0, zp, zn and the offset zpl are measured from the plate's rest position at the start of each drop
    (what the device records), time runs from each drop's first impact.
    info: per-drop arrays ``t_first_uplift`` [s] (nan if none), ``n_uplifts``, ``rest_position`` [m] (of the
    plate before the drop, from the rest position before the first drop) and ``permanent_set`` [m].

    Between drops the system settles at zero soil force (plate and node at the final plastic offset), and
    the weight is lifted and dropped again onto the loading branch (the same soil state, eq 7).
    """
    keep = tuple(keep)
    unknown = [k for k in keep if k not in SERIES]
    if unknown:
        raise ParameterError("keep", f"unknown series {unknown}; choose from {', '.join(SERIES)}")

    def one_drop(split, zp0, zpl0, branch0):
        last, rec = _run_drop(system, options, split, zp0, zpl0, branch0, keep)
        return last, {k: rec[k] - zp0 if k in DISPLACEMENTS else rec[k] for k in keep}

    return _drops(system, options, one_drop)


class _Lanes:
    """The (B,) leaves of a pytree (bool leaves too) packed into one (leaves, B) float64 array, so that the
    lanes of all of them are gathered at once: ``_Lanes(tree).take(idx)`` is ``tree`` restricted to the
    lanes ``idx`` (clipped to the range). One gather instead of one per leaf, and no scatter anywhere: XLA's
    CPU backend compiles a time loop as one function only when it holds no scatter (docs/performance.md).
    A leaf is a row, so packing is one concatenation and unpacking takes rows."""

    def __init__(self, tree):
        leaves, self.treedef = jax.tree.flatten(tree)
        self.dtypes = [jnp.result_type(x) for x in leaves]
        self.packed = self.pack(tree)

    @staticmethod
    def pack(tree):
        return jnp.stack([jnp.asarray(x, jnp.float64) for x in jax.tree.leaves(tree)], axis=0)

    def unpack(self, packed):
        return jax.tree.unflatten(self.treedef, [packed[i].astype(d) for i, d in enumerate(self.dtypes)])

    def take(self, idx, packed=None):
        """The tree at the lanes idx, of this packing or of ``packed`` (the same layout)."""
        return self.unpack(jnp.take(self.packed if packed is None else packed, idx, axis=1, mode="clip"))


def _vector_doubles(cpuinfo: str = "/proc/cpuinfo") -> int:
    """float64 lanes of one vector register of the host CPU that XLA compiles for: 8 with AVX-512 (the
    Monte Carlo programs ask XLA for 512-bit vectors, ``montecarlo.CPU_COMPILER_OPTIONS``), else 4 (AVX2, and
    wherever the CPU's flags cannot be read)."""
    try:
        with open(cpuinfo) as fh:
            for line in fh:
                if line.startswith("flags"):
                    return 8 if "avx512f" in line.split(":", 1)[-1].split() else 4
    except OSError:
        pass
    return 4


#: Samples that take the full step together in :func:`reduce_system`'s sparse mode: one vector of float64
#: (8 with AVX-512, else 4). Measured with one block of 128 samples on each kind of CPU (docs/performance.md):
#: on the AVX2 host groups of 4 ran 12-15 % faster than groups of 8 at dt = 1e-4 s and 4-8 % at 2e-4 to 1e-3 s
#: (fewer wasted lanes); on the AVX-512 host groups of 4 ran faster too but gave some lanes a different last bit.
EVENT_GROUP = _vector_doubles()


def reduce_system(system: System, options: Options, init, update, quiet=None, steps=None, tables=None):
    """Like :func:`simulate_system`, but keep no series: fold every step into running figures instead.

    ``init(record)`` and ``update(acc, record_before, record_after)`` see the records of the grid points as
    dicts (keys ``RECORD``; z0, zp, zn, zpl from the plate's rest position at the start of the drop), so that
    memory does not grow with the number of steps. Uses the same step as :func:`simulate_system`: the
    figures equal those evaluated from its series. Returns ``(acc, info)`` stacked over the drops.

    Sparse mode: many samples at once (``system`` with leaves of shape (B,), no ``vmap``), ``quiet =
    (is_quiet, quiet_update)`` and masked switching. Every sample first takes :func:`_quiet_step` and is
    folded by ``quiet_update(acc, r1)``, which must give what ``update`` gives where ``is_quiet(acc, r0,
    r1)`` holds. The samples where a switch crossed or ``is_quiet`` fails ("loud") then take the full step,
    EVENT_GROUP at a time: gathered, stepped and put back lane by lane, in a ``lax.while_loop`` that runs
    only as many groups as there are loud samples (most steps of a drop have no switch and no peak). Every
    sample's result comes from the same code whatever the other samples of the batch, so it does not depend
    on them. The while loop admits forward-mode derivatives only (``jvp``, ``jacfwd``); under ``vmap`` it
    would run every group for every sample: batch the leaves instead.

    ``steps``: an integer (it may be traced) that ends every drop's record after that many steps (at most
    ``options.n_steps``), by a ``lax.while_loop`` instead of the scan; the figures are then those of the
    shortened record, bit for bit its first steps. The Monte Carlo elasticities use it to stop where every
    sample of a block has reached its s_max (:func:`lfwd_jax.evaluate.with_peak_step`).

    ``tables``: the batch's :func:`propagators_many`, where the caller computed them (else computed here).
    """
    batched = jnp.ndim(system.m) == 1
    sparse = quiet is not None and options.switching == "masked"

    def shifted(r, zp0):
        d = dict(zip(RECORD, r))
        for k in DISPLACEMENTS:
            d[k] = d[k] - zp0
        return d

    def one_drop(split, zp0, zpl0, branch0):
        def step_and_fold(s, split_s, r, acc, zp0_s, n, y1=None):
            r_new = _step(s, options, split_s, r, n, y1)
            return r_new, update(acc, shifted(r, zp0_s), shifted(r_new, zp0_s))

        def full(r, acc, n):
            return step_and_fold(system, split, r, acc, zp0, n)

        def body(c, n):
            if not sparse:
                r, acc = c
                return full(r, acc, n), None
            # the carry is the packed (record, accumulator) of all samples, (leaves, B): the quiet step's
            # results are written into it by one concatenation, and the groups select into it. With it, each
            # sample's propagator entries for its current mode, (entries, B): the mode changes only in a full
            # step, so a group picks its samples' new entries there, and the quiet step reads them as they are
            # instead of selecting them from the four modes' tables at every step
            old, phi = c
            r, acc = lanes.unpack(old)
            is_quiet, quiet_update = quiet
            rq, ok = _quiet_step(system, options, dict(zip(entries, phi)), r)
            rq_shifted = shifted(rq, zp0)
            ok = ok & is_quiet(acc, shifted(r, zp0), rq_shifted)
            new = _Lanes.pack((rq, quiet_update(acc, rq_shifted)))
            # the samples with a switch or a peak in the step take the full step, gathered EVENT_GROUP at a
            # time: every sample's result comes from the same program whatever its neighbours
            width = ok.shape[0]
            group = min(EVENT_GROUP, width)
            loud = jnp.logical_not(ok)
            count = jnp.sum(loud)
            rank = jnp.cumsum(loud.astype(jnp.int32)) - 1  # the loud samples numbered 0, 1, ... in lane order

            def one_group(c):  # out: the packed (records, accumulators) of all samples; g: the group
                g, out, phi_out = c
                first = g * group
                idx = jnp.sum(rank[None, :] < first + jnp.arange(group)[:, None], axis=1)  # lanes of the group
                s_k, zp0_k = constants.take(idx)
                r_k, acc_k = lanes.take(idx, old)
                # the full step starts from the quiet step's propagated state (the same expression, the
                # record's first rows), so the groups need no propagator tables. Read from ``out``: a loud
                # sample is in one group only, so its lane still holds the quiet step's record here (and the
                # slots past the last loud sample are discarded); ``new`` itself is then not kept alive, which
                # spares a copy of the whole block per step
                y1_k = tuple(jnp.take(out[:N_AUG], idx, axis=1, mode="clip"))
                r_new, acc_new = step_and_fold(s_k, None, r_k, acc_k, zp0_k, n, y1_k)
                step = _Lanes.pack((r_new, acc_new))
                lane = jnp.minimum(idx, width - 1)
                # the entries of the mode each sample ends the step in: per entry and lane the table row of that
                # mode (entry-major, modes in the order of split_tables), one gather of the values
                # _coefficients would select
                rec = dict(zip(RECORD, r_new))
                rows = 4 * jnp.arange(len(entries))[:, None] + _mode_index(rec["contact"], rec["branch"])[None, :]
                phi_k = tables_packed.reshape(-1)[rows * width + lane[None, :]]
                # put back column by column, in place (no scatter, and no gather over all lanes, which cost
                # more than the step itself); the slots past the last loud sample rewrite their lane as it is
                valid = first + jnp.arange(group) < count

                def put_back(dst, src, j):
                    now = jax.lax.dynamic_slice_in_dim(dst, lane[j], 1, axis=1)
                    return jax.lax.dynamic_update_slice_in_dim(dst, jnp.where(valid[j], src[:, j:j + 1], now), lane[j], axis=1)

                for j in range(group):
                    out, phi_out = put_back(out, step, j), put_back(phi_out, phi_k, j)
                return g + 1, out, phi_out

            # as many groups as there are loud samples (most steps of a drop have none)
            _, out, phi = jax.lax.while_loop(lambda c: c[0] * group < count, one_group, (jnp.int32(0), new, phi))
            return (out, phi), None

        r0 = _initial(system, zp0, zpl0, branch0)
        c0 = (r0, init(shifted(r0, zp0)))
        if not sparse:
            last, acc = time_loop(body, c0)
            return dict(zip(RECORD, last)), acc
        constants = _Lanes((system, zp0))  # packed once per drop, outside the time loop
        entries = tuple(split)
        tables_packed = jnp.stack([t for k in entries for t in split[k]])  # (entries x 4 modes, B)
        coef0 = _coefficients(split, r0[RECORD.index("contact")], r0[RECORD.index("branch")])
        lanes = _Lanes(c0)
        packed, _ = time_loop(body, (lanes.packed, jnp.stack([coef0[k] for k in entries])))
        last, acc = lanes.unpack(packed)
        return dict(zip(RECORD, last)), acc

    def time_loop(body, c0):
        if steps is None:
            return jax.lax.scan(body, c0, jnp.arange(options.n_steps))[0]
        n0 = jnp.arange(1)[0]  # the step counter of the scan's own dtype
        last = jnp.minimum(jnp.asarray(steps, n0.dtype), options.n_steps)
        return jax.lax.while_loop(lambda c: c[0] < last, lambda c: (c[0] + 1, body(c[1], c[0])[0]), (n0, c0))[1]

    if tables is None and batched:
        tables = propagators_many(system, options)
    return _drops(system, options, one_drop, tables)


# ----------------------------------------------------------------------------------------------------------
# checks that need concrete numbers (run by the Python API before compiling)


def mode_rates(system: System) -> tuple[float, float, float]:
    """Rates of the four modes' eigenvalues lambda [1/s]: (largest damped angular frequency |Im lambda|,
    fastest real decay rate |lambda| of the weight and plate, fastest rate |lambda| of any kind).

    With near field, each mode's fastest real eigenvalue belongs to the massless node (rate about
    (K_p + K_i) / C_i) and is left out of the second figure: the exact propagators resolve it, and it is
    bounded by the third (the squarings). Without near field zn = zp and the node adds a zero eigenvalue.
    """
    omega = real = fastest = 0.0
    for A in numeric_mode_matrices(system)[:, :N_STATE, :N_STATE]:
        lam = np.linalg.eigvals(A)
        fastest = max(fastest, float(np.max(np.abs(lam))))
        omega = max(omega, float(np.max(np.abs(lam.imag))))
        decay = np.sort(np.abs(lam[np.abs(lam.imag) <= 1e-9 * np.abs(lam)].real))
        if system.nearfield and not system.rigid:
            decay = decay[:-1]
        if decay.size:
            real = max(real, float(decay[-1]))
    return omega, real, fastest


def _down(x: float, digits: int = 3) -> float:
    """``x`` rounded down to ``digits`` significant digits, so that a printed limit is itself accepted
    (2.365e-4 -> 2.36e-4, where "%.3g" gives 2.37e-4)."""
    if not (math.isfinite(x) and x > 0):
        return x
    unit = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return math.floor(x / unit * (1 + 1e-12)) * unit


def resolution_check(system: System, options: Options, samples_per_period: float = 20.0,
                     steps_per_decay: float = 1.0) -> tuple[float, ParameterError | None]:
    """The checks of :func:`check_resolution` for a system with concrete values, from one eigenvalue
    computation: ``(limit, error)``, the largest dt [s] that all three accept and the ParameterError that
    ``options.dt`` gets (None where it passes). A Monte Carlo study checks the corners of its sampled box
    with it and reports the error of the corner with the smallest limit."""
    omega, real, rate = mode_rates(system)
    period = 2 * np.pi / omega if omega > 0 else np.inf
    limits = (period / samples_per_period, steps_per_decay / real if real > 0 else np.inf,
              0.5 * 2.0**options.squarings / rate if rate > 0 else np.inf)  # oscillation, decay, node
    error = None
    if omega > 0 and options.dt > limits[0] * (1 + 1e-12):
        error = ParameterError(
            "simulation.dt",
            f"{options.dt:g} s is too coarse for the stiffest mode (period {period * 1e3:.3g} ms): "
            f"dt must be <= {_down(limits[0]):.3g} s",
        )
    elif real * options.dt > steps_per_decay * (1 + 1e-12):
        error = ParameterError(
            "simulation.dt",
            f"{options.dt:g} s is too coarse for the fastest decaying mode (rate {real:.3g} 1/s, an overdamped "
            f"plate): dt must be <= {_down(limits[1]):.3g} s",
        )
    elif rate * options.dt / 2.0**options.squarings > 0.5:
        error = ParameterError(
            "soil.K_p",
            f"the near-field node is too stiff for dt = {options.dt:g} s (rate {rate:.3g} 1/s); "
            f"use dt <= {_down(limits[2]):.3g} s or a smaller K_p",
        )
    return float(min(limits)), error


def check_resolution(system: System, options: Options, samples_per_period: float = 20.0, steps_per_decay: float = 1.0) -> None:
    """Raise ParameterError if dt is too coarse for the stiffest oscillation or the fastest decay, or the
    node too stiff for the propagators.

    - oscillation: dt <= period / ``samples_per_period`` (20) of the fastest damped mode;
    - decay: dt * rate <= ``steps_per_decay`` (1) for the fastest real mode of the weight and plate, such as
      an overdamped plate (rate about C/M). Between switches the propagators are exact at any dt, but the
      switch corrections expand the new mode's response over the step's tail to second order
      (:func:`_impulse_response`); far past dt * rate = 1 that series diverges (an overdamped plate at
      dt * rate = 15 gave a peak acceleration 22 times too large, with no error). Over a random sweep of
      lumped soils the worst error of s_max, the peak velocity and buffer force, the contact time and the
      permanent set was 1e-6 up to dt * rate = 1, 1e-5 up to 2, 4e-5 up to 4, and of order one beyond 4;
    - node: rate * dt / 2^squarings <= 1/2 for the fastest eigenvalue of any kind.
    """
    try:
        _, error = resolution_check(system, options, samples_per_period, steps_per_decay)
    except Exception:  # noqa: BLE001 - abstract (traced) values: nothing to check
        return
    if error is not None:
        raise error
