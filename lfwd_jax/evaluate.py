"""Evaluation of a drop as the device reports it: s_max, Evd, s/v, contact duration, peak forces.

Peaks are refined inside the step with the cubic Hermite interpolant of the sampled value and its rate
(zp with vp, vp with ap, Fb with dFb/dt, Fs with dFs/dt), so they do not suffer the O(dt^2) error of a
grid maximum.
All functions are jax-traceable (vmap, grad).
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from .constants import EVD_FACTOR, EVD_STRESS
from .hermite import hermite_interior_max
from .solver import PEAKS

#: Keys of the per-drop evaluation, with units in the names.
EVALUATION_KEYS = (
    "s_max_mm",
    "Evd_MN_m2",
    "s_over_v_ms",
    "plate_velocity_max_m_s",
    "buffer_force_max_N",
    "soil_force_max_N",
    "plate_acceleration_max_m_s2",
    "contact_duration_s",
    "n_uplifts",
    "permanent_set_mm",
)


def refined_max(x, dx, dt, valid=None, samples=None):
    """Maximum of a sampled function from its samples x and rates dx (last axis is time), step dt [s].

    Inside each step where dx turns from positive to non-positive, the maximum of the cubic Hermite
    interpolant is used. ``valid`` (shape of x[..., 1:]) masks steps where the rate jumps; ``samples``
    (shape of x) masks samples that do not count. Masked entries are replaced before any arithmetic
    ("double where"), so gradients stay finite.
    """
    if samples is not None:
        both = samples[..., 1:] & samples[..., :-1]
        valid = both if valid is None else valid & both
    interior = hermite_interior_max(x[..., :-1], dx[..., :-1] * dt, x[..., 1:], dx[..., 1:] * dt, valid)
    on_grid = x if samples is None else jnp.where(samples, x, -jnp.inf)
    return jnp.maximum(jnp.max(on_grid, axis=-1), jnp.max(interior, axis=-1))


def evd(s_max, plate_radius, stress=EVD_STRESS):
    """Dynamic deformation modulus Evd [Pa] = 1.5 r sigma / s_max (sigma = 0.1 MN/m^2 by the standard)."""
    return EVD_FACTOR * plate_radius * stress / s_max


def first_impact_mask(event):
    """True for the samples of the first impact: before the first re-contact of the weight (event 3).

    The device evaluates the first loading only; a later landing of the weight is a new impact.
    """
    return jnp.cumsum(event == 3, axis=-1) == 0


def s_max_figures(s_max, plate_radius):
    """s_max_mm and Evd_MN_m2 from s_max [m]."""
    return {"s_max_mm": s_max * 1e3, "Evd_MN_m2": evd(s_max, plate_radius) / 1e6}


def _figures(s_max, v_max, Fb_max, Fs_max, a_max, info, plate_radius):
    """The evaluation dict from the peaks of the first impact and the per-drop ``info`` of the solver."""
    return {
        **s_max_figures(s_max, plate_radius),
        "s_over_v_ms": s_max / v_max * 1e3,
        "plate_velocity_max_m_s": v_max,
        "buffer_force_max_N": Fb_max,
        "soil_force_max_N": Fs_max,
        "plate_acceleration_max_m_s2": a_max,
        "contact_duration_s": info["t_first_uplift"],
        "n_uplifts": info["n_uplifts"],
        "permanent_set_mm": info["permanent_set"] * 1e3,
    }


def evaluate_drops(series, info, dt, plate_radius):
    """Per-drop evaluation from the series of :func:`lfwd_jax.solver.simulate_system` (leading axis: drop).

    Peaks (s_max, plate velocity, buffer and soil force, acceleration) are those of the first impact, i.e.
    of the samples before the weight lands again (re-contact).
    """
    first = first_impact_mask(series["event"])
    step_ok = first[..., 1:] & (series["event"][..., 1:] == 0)  # no switch in the step: rates continuous

    def masked(x):
        return jnp.where(first, x, -jnp.inf)

    in_contact = (series["contact"][..., 1:] > 0.5) & (series["contact"][..., :-1] > 0.5)

    def peak(x, rate, valid, event):  # refined between the switches, and in a step with a switch its own peak
        inside = refined_max(series[x], series[rate], dt, valid=valid, samples=first)
        return jnp.maximum(inside, jnp.max(masked(series[event]), axis=-1))

    s_max = peak("zp", "vp", step_ok, "zp_event")
    v_max = peak("vp", "ap", step_ok, "vp_event")  # vp kinks at a switch
    Fb_max = peak("Fb", "dFb", step_ok & in_contact, "Fb_event")
    Fs_max = peak("Fs", "dFs", step_ok, "Fs_event")
    a_max = peak("ap", "jerk", step_ok, "ap_event")  # ap jumps at a switch (the impact: c v1 / M)
    return _figures(s_max, v_max, Fb_max, Fs_max, a_max, info, plate_radius)


# Running form of :func:`evaluate_drops` for :func:`lfwd_jax.solver.reduce_system`: the same masks and the
# same refined maxima, applied to one step (two grid points) at a time, so that no series is stored.

_PEAKS = ("s", "v", "Fb", "Fs", "a")

#: The sampled value behind each running peak.
_GRID = dict(s="zp", v="vp", Fb="Fb", Fs="Fs", a="ap")

#: The refined peaks of the running figures: (accumulator key, sampled value, its rate), in the order of
#: the solver's PEAKS (whose record holds each value's peak inside a step with a switch as value + "_event").
_REFINED = tuple((key, value, rate) for key, (value, rate) in zip(("s", "v", "Fb", "Fs", "a"), PEAKS, strict=True))

# ``peaks``: the running peaks kept (default all; ("s",) for s_max alone, see :func:`running_fold`).


def _refined(peaks):
    return tuple(x for x in _REFINED if x[0] in peaks)


def running_init(r, peaks=_PEAKS):
    """Accumulator at a drop's first grid point (its first-impact flag and the peaks on that sample)."""
    first = r["event"] != 3
    return dict(first=first, **{k: jnp.where(first, r[_GRID[k]], -jnp.inf) for k in peaks})


def running_update(acc, r0, r1, dt, peaks=_PEAKS):
    """Fold the step from grid point r0 to r1 into the accumulator (masks exactly as in evaluate_drops)."""
    refined = _refined(peaks)
    first1 = acc["first"] & (r1["event"] != 3)
    samples = jnp.stack([acc["first"], first1], axis=-1)  # time last: works for batched records too
    step_ok = first1 & (r1["event"] == 0)
    in_contact = (r1["contact"] > 0.5) & (r0["contact"] > 0.5)

    # the refined peaks in one call (one Newton iteration in the program instead of four); a step with a
    # switch has its own peaks in the record (the rates jump at the switch)
    both = lambda k: jnp.stack([r0[k], r1[k]], axis=-1)  # noqa: E731 - time last: batched records work too
    x = jnp.stack([both(a) for _, a, _ in refined])
    dx = jnp.stack([both(b) for _, _, b in refined])
    valid_of = dict(s=step_ok, v=step_ok, Fb=step_ok & in_contact, Fs=step_ok, a=step_ok)
    valid = jnp.stack([valid_of[k] for k, _, _ in refined])[..., None]
    inside = refined_max(x, dx, dt, valid=valid, samples=jnp.broadcast_to(samples, x.shape))
    new = {key: jnp.maximum(p, jnp.where(first1, r1[value + "_event"], -jnp.inf))
           for (key, value, _), p in zip(refined, inside)}
    out = {k: jnp.maximum(acc[k], new[k]) for k in peaks}
    out["first"] = first1
    return out


def running_quiet(acc, r0, r1, dt, peaks=_PEAKS):
    """True where :func:`running_update` of a step without a switch reduces to :func:`running_grid`: for each
    refined peak (zp with vp, vp with ap, Fb with dFb, Fs with dFs, ap with jerk) the rate does not turn inside the step,
    or the step cannot raise the running maximum, or the first impact is over. The peaks are evaluated as
    one stacked array (as one expression per peak they cost the Monte Carlo a sixth of its throughput).

    The bound: on [0, 1] the cubic Hermite interpolant p = h00 x0 + h10 d0 + h01 x1 + h11 d1 has
    h00 + h01 = 1 (both >= 0) and |h10|, |h11| <= 4/27, so p <= max(x0, x1) + 4/27 (|d0| + |d1|) (slopes
    d = rate dt). Below the running maximum such a step changes nothing.
    """
    refined = _refined(peaks)
    stack = lambda rec, i: jnp.stack([rec[k[i]] for k in refined])  # noqa: E731
    x0, x1, d0, d1 = stack(r0, 1), stack(r1, 1), stack(r0, 2), stack(r1, 2)
    best = stack(acc, 0)
    turns = (d0 > 0) & (d1 <= 0)
    bound = jnp.maximum(x0, x1) + 4.0 / 27.0 * (jnp.abs(d0) + jnp.abs(d1)) * dt
    quiet = jnp.all(jnp.logical_not(turns) | (bound < best), axis=0)
    return quiet | jnp.logical_not(acc["first"])


def running_grid(acc, r1, peaks=_PEAKS):
    """:func:`running_update` for a quiet step (no switch, no peak inside it): fold the grid point r1.

    Exact: the accumulator already holds the step's first grid point, so the maximum over both grid points
    equals the maximum with the last one."""
    first = acc["first"]
    out = {k: jnp.maximum(acc[k], jnp.where(first, r1[_GRID[k]], -jnp.inf)) for k in peaks}
    out["first"] = first
    return out


def running_fold(dt, sparse=False, s_max_only=False):
    """``(init, update, quiet)`` for :func:`lfwd_jax.solver.reduce_system`: the running figures at step
    ``dt`` [s], with the sparse pair ``quiet`` (else None).

    ``s_max_only``: only the running s_max, and the step that set it (:func:`with_peak_step`): the other
    peaks neither kept nor refined, so that only the steps with a switch or with the peak of zp take the
    event code.
    """
    peaks = ("s",) if s_max_only else _PEAKS
    fold = (partial(running_init, peaks=peaks), partial(running_update, dt=dt, peaks=peaks),
            (partial(running_quiet, dt=dt, peaks=peaks), partial(running_grid, peaks=peaks)) if sparse else None)
    return with_peak_step(*fold) if s_max_only else fold


def with_peak_step(init, update, quiet=None):
    """``(init, update, quiet)`` of the running figures (:func:`running_init`, :func:`running_update` and
    the sparse pair of :func:`running_quiet`, :func:`running_grid`) that also count the steps: ``acc["n"]``
    the steps folded, ``acc["n_s"]`` the step after which the running s_max last rose.

    A record ended after ``n_s`` steps (:func:`lfwd_jax.solver.reduce_system`'s ``steps``) has the same
    s_max as the whole record, bit for bit, and so the same Evd and the same derivatives of both: the
    running maximum takes the value (and the tangent) of the step that set it.
    """
    def counted(acc, out):
        n = acc["n"] + 1
        return {**out, "n": n, "n_s": jnp.where(out["s"] > acc["s"], n, acc["n_s"])}

    def init_n(r):
        acc = init(r)
        zero = jnp.zeros(jnp.shape(acc["s"]), jnp.int32)
        return {**acc, "n": zero, "n_s": zero}

    def update_n(acc, r0, r1):
        return counted(acc, update(acc, r0, r1))

    if quiet is None:
        return init_n, update_n, None
    is_quiet, quiet_update = quiet
    return init_n, update_n, (is_quiet, lambda acc, r1: counted(acc, quiet_update(acc, r1)))


def running_figures(acc, info, plate_radius):
    """The evaluation dict (as :func:`evaluate_drops`) from the accumulators of the drops."""
    return _figures(acc["s"], acc["v"], acc["Fb"], acc["Fs"], acc["a"], info, plate_radius)
