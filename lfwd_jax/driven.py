"""Load-driven mode: a measured force history drives the plate, and the soil is simulated under it.

Load-cell devices (ASTM E2583) record the force under the buffer. Here that force F(t) [N] (positive =
pushing the plate down), sampled at t_k = k / fs and joined by lines or by a cubic with the uplift located
(``interpolation``, :func:`cubic_nodes`), replaces the buffer force in the plate's equation of motion
(``system.vector_field(..., force=F)``):

    M dvp/dt = F(t) - Fplate,   Fplate and the cone node as in the main model (eqs 14, 21, 22, 25, 26, A11.2)

There is no drop weight and no contact/uplift logic: the plate stays on the soil, as in the main model.
The only switches are the saw-tooth reversals of the soil (eqs 5-7).

How it is solved (as :mod:`lfwd_jax.solver` does). The force and its slope ride along in an augmented
state y = [z0, v0, zp, vp, zn, 1, zpl, F, dF/dt] (the weight's entries stay 0), so that on each loading
branch dy/dt = A y exactly (``system.driven_mode_matrix``) and one step of length h is the exact
propagator exp(A h), computed once per run with ``solver.expm_fixed``. Each force interval is split into
``substeps`` steps; at the start of a step F and dF/dt are set from the samples (the line between them, or
the cubic's values at the step's ends). After each step the
signed node velocity (the reversal function) is checked; a reversal inside the step is located as the root
of its cubic Hermite interpolant (``hermite_root``), the new plastic offset follows from eqs (6)/(7) at the
node position there, and the rest of the step is redone in the new branch (``solver._reversal``), exactly as
in the drop simulation. Between reversals the solution is therefore exact for the force linear over each step,
whatever the step; the step only bounds the error of a located reversal (second order in h per reversal,
docs/driven.md) and keeps reversals at most one per step (they are half a soil period, milliseconds,
apart). The default h <= 2e-5 s (``MAX_STEP``) is within the range where the drop solver's reversals are
accurate to ~1e-9 of s_max (docs/accuracy.md); docs/driven.md shows the error against the substeps.

At the impact the recorded force jumps inside a sample interval. Given the impact time (``onset``), the
plate rests until then and the partial interval up to the next sample is propagated exactly with the force
just after the jump extrapolated from the following samples (:func:`onset_state`); the load-driven fit fits
that onset as the drop fit fits its impact time.

Everything is traceable: :func:`run_driven` works under ``jit``, ``vmap`` and ``jacfwd``/``grad`` with respect
to the device and soil leaves, the force samples and the onset.
"""
from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .device import Device
from .errors import ParameterError
from .hermite import hermite_value
from .soil import SOIL_MODELS, Rigid
from .solver import (
    REV_TOL,
    _coefficients,
    _keep,
    _located,
    _modes,
    _pattern,
    _propagate,
    _rates,
    _reversal,
    _reversal_function,
    _state_at,
    expm_fixed,
    numeric_mode_matrices,
    split_tables,
)
from .system import N_AUG, N_STATE, System, assemble, driven_mode_matrix

#: Series :func:`run_driven` can return, sampled at the force samples: plate displacement zp [m], velocity
#: vp [m/s], acceleration ap [m/s^2]; cone node zn [m] and its velocity vn [m/s] (equal to zp, vp without near
#: field); soil force Fs [N]; plastic offset zpl [m]; branch (0 loading, 1 unloading); n_reversals (count).
DRIVEN_SERIES = ("zp", "vp", "ap", "zn", "vn", "Fs", "zpl", "branch", "n_reversals")

#: Default series.
DRIVEN_KEEP = ("zp", "vp", "ap", "Fs")

#: Largest step [s] of the default number of substeps per force sample.
MAX_STEP = 2e-5

#: Scaling-and-squaring depth of the driven propagators (as ``Options.squarings``).
SQUARINGS = 12


def default_substeps(fs: float) -> int:
    """Substeps per force sample so that the step 1 / (fs substeps) is <= MAX_STEP (2e-5 s)."""
    return max(1, int(math.ceil(1.0 / (float(fs) * MAX_STEP) - 1e-9)))


def driven_propagators(system: System, h: float):
    """Exact step propagators of the two branches, as a (4, 5, 9) array in the solver's mode order."""
    return jnp.stack([expm_fixed(driven_mode_matrix(system, b), h, SQUARINGS)[:N_STATE] for _, b in _modes()])


#: How :func:`run_driven` joins the force samples: ``"linear"`` (piecewise linear) or ``"cubic"`` (a cubic
#: Hermite interpolant inside each loaded stretch, the uplift located; :func:`cubic_nodes`).
INTERPOLATIONS = ("linear", "cubic")


def _shifted(x, k: int, fill):
    """x[i + k] (zero-based, fill outside the array)."""
    pad = jnp.full((abs(k),), fill, x.dtype)
    return jnp.concatenate([x[k:], pad]) if k > 0 else jnp.concatenate([pad, x[:k]])


def _parabola(f0, f1, f2):
    """(a, b) of the parabola f0 + a x + b x^2 through f0, f1, f2 at x = 0, 1, 2 (a: the one-sided
    second-order slope at x = 0, times the spacing)."""
    return 0.5 * (-3.0 * f0 + 4.0 * f1 - f2), 0.5 * (f0 - 2.0 * f1 + f2)


def cubic_nodes(force, m: int, loaded):
    """The ``"cubic"`` force at the m + 1 nodes t_k + j T / m, j = 0 .. m, of every sample interval k: shape
    (n - 1, m + 1), the last node of an interval the next sample; the steps between nodes take it linear.

    A buffer force is smooth while the plate is loaded, except where the load starts and ends. Inside a
    stretch of ``loaded`` samples the samples are joined by a cubic Hermite interpolant (``hermite_value``)
    with slopes from central differences (Catmull-Rom, second order), one-sided second-order differences at
    the stretch's first and last samples and the secant in a stretch of two: its error is third order in the
    interval T instead of the line's second, whose curvature error was 0.5 % of the plate acceleration's
    peak at 2 kHz (docs/driven.md). At the uplift the force falls to zero with a kink inside an interval:
    from the stretch's last sample k the force follows the parabola through samples k - 2, k - 1 and k to
    its first zero in (0, T] and rises linearly from there to sample k + 1 (the line put the kink at the
    sample and cost 5 % of that peak just after the uplift). Where the stretch starts (an impact's jump inside
    the interval, unless :func:`onset_state` resolves it) and outside the loaded stretches the force stays
    linear. ``loaded``: (n,) booleans, e.g. the samples beyond the force's noise."""
    F = jnp.asarray(force, jnp.float64)
    L = jnp.asarray(loaded, bool)
    Fp, Fp2, Fn, Fn2 = (_shifted(F, k, 0.0) for k in (-1, -2, 1, 2))
    Lp, Lp2, Ln, Ln2 = (_shifted(L, k, False) for k in (-1, -2, 1, 2))
    # slopes per sample interval (dF/dt times T)
    d = jnp.where(Lp & Ln, 0.5 * (Fn - Fp),
                  jnp.where(Ln, jnp.where(Ln2, _parabola(F, Fn, Fn2)[0], Fn - F),
                            jnp.where(Lp2, -_parabola(F, Fp, Fp2)[0], F - Fp)))
    th = jnp.arange(m + 1, dtype=jnp.float64) / m
    F0, F1, d0, d1 = F[:-1, None], F[1:, None], d[:-1, None], d[1:, None]
    line = F0 + (F1 - F0) * th
    cubic = hermite_value(th, F0, d0, F1, d1)
    # the uplift: F(k + theta) = F_k + a theta + b theta^2 from the last three loaded samples; its first zero
    # theta_u = 2 F_k / (-a + sqrt(a^2 - 4 b F_k)) where the force falls (a < 0) and reaches zero
    a, b = d0, _parabola(F0, Fp[:-1, None], Fp2[:-1, None])[1]
    disc = a * a - 4.0 * b * F0
    falls = (L[:-1] & ~L[1:] & Lp[:-1] & Lp2[:-1])[:, None] & (a < 0) & (disc >= 0) & (F0 > 0)
    th_u = 2.0 * F0 / jnp.where(falls, -a + jnp.sqrt(jnp.where(falls, disc, 1.0)), 1.0)  # masked: no nan
    falls = falls & (th_u < 1.0)
    th_u = jnp.where(falls, th_u, 0.5)
    uplift = jnp.where(th < th_u, F0 + th * (a + th * b), F1 * (th - th_u) / (1.0 - th_u))
    both = (L[:-1] & L[1:])[:, None]
    return jnp.where(both, cubic, jnp.where(falls, uplift, line))


def _substep(s: System, split, h: float, carry, F0, S_k):
    """One step of length h from a force F0 [N] rising at S_k [N/s] (linear over the step)."""
    y, branch, n_rev = carry
    one = jax.lax.stop_gradient(y[5])  # exactly 1; see solver._keep
    F1 = F0 + S_k * h
    y1 = _keep(_propagate(_coefficients(split, 0.0, branch), y + (F0, S_k))[:N_AUG], one)
    d0 = _keep(_rates(s, y, 0.0, branch, force=F0), one)
    d1 = _keep(_rates(s, y1, 0.0, branch, force=F1), one)
    (a0, r0), (a1, r1) = _reversal_function(d0, branch), _reversal_function(d1, branch)
    hit = a1 < -REV_TOL  # a sign flip of a node velocity at round-off is not a reversal (solver.REV_TOL)
    theta = _keep(jnp.where(hit, _located(hit, a0, r0 * h, a1, r1 * h), 1.0), one)
    yt = _keep(_state_at(theta, y, d0, y1, d1, h), one) + (y[5], y[6])
    d_t = _keep(_rates(s, yt, 0.0, branch, force=F0 + S_k * theta * h), one)
    y_rev = _reversal(s, y1, yt, d_t, 0.0, branch, y[6], (1.0 - theta) * h)
    y_new = _keep(tuple(jnp.where(hit, a, b) for a, b in zip(y_rev, y1)), one)
    return y_new, jnp.where(hit, 1.0 - branch, branch), n_rev + hit.astype(n_rev.dtype)


def _observe(s: System, carry, F, keep):
    y, branch, n_rev = carry
    d = _rates(s, y, 0.0, branch, force=F)
    obs = dict(zp=y[2], vp=y[3], ap=d["dvp"], zn=y[4], vn=d["dzn"], Fs=d["Fs"], zpl=y[6], branch=branch,
               n_reversals=n_rev)
    return tuple(obs[k] for k in keep)


def onset_state(system: System, force, fs: float, onset, squarings: int = SQUARINGS, pieces: int = 0):
    """The state at the first force sample after an impact at ``onset`` [s after the first sample], and
    that sample's index k0 (traced int): the plate at rest until the onset, then driven by the force.

    At the impact the buffer force jumps (by k z0pre + c v, eq 17 and A11.1), at an instant inside the
    sample interval ((k0 - 1) T, k0 T]; interpolating across it, as :func:`run_driven` does between samples,
    spreads the jump over the whole interval. Here the force is 0 before the onset and, on the partial
    interval tau = k0 T - onset in (0, T] after it, the samples' curve extrapolated back to the onset (at
    least 0): the line through samples k0 and k0 + 1 (``pieces`` = 0, the force just after the jump to second
    order in T), or the parabola through samples k0 .. k0 + 2 (third order), taken linear between ``pieces``
    equal steps. The plate moves from rest on the loading branch, with the exact propagator exp(A tau) or that
    of a piece (no reversal: the first comes at the peak settlement, milliseconds later).
    Differentiable in ``onset`` (through tau and the force after the jump) and the model's leaves.
    """
    T = 1.0 / float(fs)
    force = jnp.asarray(force, jnp.float64)
    n = force.shape[0]
    t = jnp.asarray(onset, jnp.float64)
    k0 = jnp.clip(jnp.floor(jax.lax.stop_gradient(t) / T) + 1.0, 1.0, n - 2.0)
    tau = k0 * T - t
    k0 = k0.astype(jnp.int32)
    F1, F2 = force[k0], force[k0 + 1]
    zero = 0.0 * system.M
    if not pieces:
        F_on = jnp.maximum(F1 - (F2 - F1) * (tau / T), 0.0)
        rest = jnp.stack([zero, zero, zero, zero, zero, 1.0 + zero, zero, F_on, (F1 - F_on) / tau])
        y = expm_fixed(driven_mode_matrix(system, 0.0), tau, squarings)[:N_STATE] @ rest
        return (y[0], y[1], y[2], y[3], y[4], 1.0 + zero, zero), k0
    F3 = force[jnp.minimum(k0 + 2, n - 1)]
    a, b = _parabola(F1, F2, F3)  # F(k0 + x) = F1 + a x + b x^2
    x = -(tau / T) * (1.0 - jnp.arange(pieces + 1, dtype=jnp.float64) / pieces)  # the nodes, onset to k0
    F_nodes = jnp.maximum(F1 + x * (a + x * b), 0.0)
    piece = tau / pieces
    phi = expm_fixed(driven_mode_matrix(system, 0.0), piece, squarings)[:N_STATE]

    def step(y, f):
        F0, F_end = f
        return jnp.concatenate([phi @ jnp.concatenate([y, jnp.stack([F0, (F_end - F0) / piece])]), y[N_STATE:]]), None

    y0 = jnp.stack([zero, zero, zero, zero, zero, 1.0 + zero, zero])
    y, _ = jax.lax.scan(step, y0, (F_nodes[:-1], F_nodes[1:]))
    return (y[0], y[1], y[2], y[3], y[4], 1.0 + zero, zero), k0


@partial(jax.jit, static_argnames=("fs", "substeps", "keep", "interpolation"))
def run_driven(device: Device, soil, force, fs: float, substeps: int, keep: tuple = DRIVEN_KEEP, onset=None,
               interpolation: str = "linear", load_threshold=0.0):
    """Pure load-driven simulation: a dict of (n,) arrays for ``keep`` (see ``DRIVEN_SERIES``), sampled at
    t_k = k / fs, k = 0..n-1, for the force samples ``force`` [N] (shape (n,), positive pushing the plate
    down). The plate starts at rest on the loading branch.

    ``interpolation`` (static): how the samples are joined, ``"linear"`` (piecewise linear) or ``"cubic"``
    (a cubic inside each stretch of samples above ``load_threshold`` [N], with the uplift located,
    :func:`cubic_nodes`; what the load-driven fit uses).

    ``onset`` [s after the first sample], if given, is the impact: the plate stays at rest until then, the
    force samples before it are not used, and the jump of the force inside its sample interval is
    resolved (:func:`onset_state`; with ``"cubic"`` from a parabola through the next three samples). It must
    lie in [0, (n - 2) / fs).

    ``fs`` [Hz] and ``substeps`` (steps per force interval) are static. No validation: use
    :func:`simulate_driven` for checked input. Works under ``jit``, ``vmap`` and ``jacfwd``/``grad`` with
    respect to the device and soil leaves, the force and the onset.
    """
    keep = tuple(keep)
    m = int(substeps)
    s = assemble(device, soil.coefficients(device.plate_radius))
    h = 1.0 / (float(fs) * m)
    split = split_tables(driven_propagators(s, h), _pattern(s, driven=True))
    force = jnp.asarray(force, jnp.float64)
    n = force.shape[0]
    zero = 0.0 * s.M
    rest = ((zero, zero, zero, zero, zero, 1.0 + zero, zero), zero, zero)
    index = jnp.arange(n - 1)
    cubic = interpolation == "cubic"
    if onset is not None:
        # the onset's interval is up to substeps steps long: as many more squarings cover it (linear), or as
        # many pieces of at most one step (cubic)
        y0, k0 = onset_state(s, force, fs, onset, SQUARINGS if cubic else SQUARINGS + math.ceil(math.log2(m)),
                             pieces=m if cubic else 0)
    if cubic:
        loaded = force > load_threshold
        if onset is not None:
            loaded = loaded & (jnp.arange(n) >= k0)
        nodes = cubic_nodes(force, m, loaded)  # (n - 1, m + 1)
        F_sub, S_sub = nodes[:, :-1], (nodes[:, 1:] - nodes[:, :-1]) / h
    else:
        F_k, S_k = force[:-1], (force[1:] - force[:-1]) * float(fs)
        F_sub = F_k[:, None] + S_k[:, None] * (jnp.arange(m, dtype=jnp.float64) * h)
        S_sub = jnp.broadcast_to(S_k[:, None], F_sub.shape)

    def interval(carry, xs):
        k, F, S = xs  # the force at the interval's substep nodes and its slopes

        def step(c, f):
            return _substep(s, split, h, c, f[0], f[1]), None

        out = _observe(s, carry, F[0] if onset is None else jnp.where(k < k0, 0.0, F[0]), keep)  # the incoming carry (see solver._run_drop)
        carry, _ = jax.lax.scan(step, carry, (F, S))
        if onset is not None:  # at rest until the onset's interval, which ends in the onset's state
            carry = jax.tree_util.tree_map(lambda r, a, b: jnp.where(k + 1 < k0, r, jnp.where(k + 1 == k0, a, b)),
                                           rest, (y0, zero, zero), carry)
        return carry, out

    last, rec = jax.lax.scan(interval, rest, (index, F_sub, S_sub))
    final = _observe(s, last, force[-1], keep)
    return {k: jnp.concatenate([a, jnp.asarray(b)[None]]) for k, a, b in zip(keep, rec, final)}


# ----------------------------------------------------------------------------------------------------------
# validated wrapper


def check_driven_inputs(soil, force, fs, device: Device, substeps, keep) -> tuple[np.ndarray, float, int, tuple]:
    """Validate the inputs of :func:`simulate_driven`; return (force, fs, substeps, keep) normalised.

    Raises ParameterError naming the field: ``driven.force`` (finite 1-D, >= 2 samples), ``driven.fs``
    (> 0 Hz), ``driven.substeps`` (integer >= 1, step fine enough for the stiffest soil mode), ``soil``,
    ``device``, ``keep``, ``soil.K_p`` (near-field node too stiff for the step).
    """
    if not isinstance(device, Device):
        raise ParameterError("device", f"must be a lfwd_jax.Device, got {type(device).__name__}")
    models = tuple(c for c in SOIL_MODELS.values() if c is not Rigid)
    if not isinstance(soil, models):
        names = ", ".join(n for n, c in SOIL_MODELS.items() if c is not Rigid)
        raise ParameterError("soil", f"must be one of the soil models {names} (rigid ground cannot be driven), "
                                     f"got {type(soil).__name__}")
    if isinstance(fs, bool) or not isinstance(fs, (int, float, np.integer, np.floating)) or not np.isfinite(fs) or fs <= 0:
        raise ParameterError("driven.fs", f"must be a finite number > 0 Hz, got {fs!r}")
    fs = float(fs)
    try:
        if np.iscomplexobj(force):  # float() would drop the imaginary part with only a ComplexWarning
            raise TypeError
        arr = np.asarray(force, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError("driven.force", "must be a 1-D array of numbers in N") from None
    if arr.ndim != 1 or arr.size < 2:
        raise ParameterError("driven.force", f"must be a 1-D array of >= 2 samples in N, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise ParameterError("driven.force", f"must be finite, got {arr[bad]} at sample {bad}")
    if substeps is None:
        substeps = default_substeps(fs)
        if substeps > 100_000:  # the default, not a value the user gave: name the rate
            raise ParameterError("driven.fs", f"{fs:g} Hz is too low: its default of steps <= 2e-5 s would take "
                                 f"{substeps} substeps per force interval (at most 100000)")
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or not 1 <= substeps <= 100_000:
        raise ParameterError("driven.substeps", f"must be an integer in [1, 100000], got {substeps!r}")
    substeps = int(substeps)
    if (arr.size - 1) * substeps > 5e7:
        raise ParameterError("driven.substeps", f"(samples - 1) * substeps must be <= 5e7, got {(arr.size - 1) * substeps:.3g}")
    keep = tuple(keep)
    unknown = [k for k in keep if k not in DRIVEN_SERIES]
    if unknown or not keep:
        raise ParameterError("keep", f"unknown series {unknown}; choose from {', '.join(DRIVEN_SERIES)}")
    _check_step(assemble(device, soil.coefficients(device.plate_radius)), 1.0 / (fs * substeps), fs)
    return arr, fs, substeps, keep


def _check_step(system: System, h: float, fs: float, samples_per_period: float = 20.0) -> None:
    try:
        A = numeric_mode_matrices(system, driven=True)[:, :N_STATE, :N_STATE][:, 2:, 2:]  # plate and node
        lam = np.linalg.eigvals(A)
    except Exception:  # noqa: BLE001 - abstract values: nothing to check
        return
    omega, rate = float(np.max(np.abs(lam.imag))), float(np.max(np.abs(lam)))
    if omega > 0 and h > 2 * np.pi / omega / samples_per_period * (1 + 1e-12):
        need = int(math.ceil(omega * samples_per_period / (2 * np.pi * fs)))
        raise ParameterError(
            "driven.substeps",
            f"step {h:g} s is too coarse for the soil's oscillation (period {2e3 * np.pi / omega:.3g} ms): "
            f"use substeps >= {need}",
        )
    if rate * h / 2.0**SQUARINGS > 0.5:
        raise ParameterError("soil.K_p", f"the near-field node is too stiff for the step {h:g} s (rate {rate:.3g} 1/s)")


def check_onset(onset, n: int, fs: float) -> float | None:
    """``onset`` [s] as a float (or None), else ParameterError ``driven.onset``: in [0, (n - 2) / fs)."""
    if onset is None:
        return None
    end = (n - 2) / fs
    if isinstance(onset, bool) or not isinstance(onset, (int, float, np.integer, np.floating)) or not 0 <= onset < end:
        raise ParameterError("driven.onset", f"must be a time in [0, {end:.6g}) s (before the last two force samples), got {onset!r}")
    return float(onset)


def simulate_driven(soil, force, fs: float, device: Device | None = None, substeps: int | None = None,
                    keep: tuple = DRIVEN_KEEP, onset: float | None = None, interpolation: str = "linear",
                    load_threshold: float = 0.0) -> dict:
    """Load-driven simulation: the measured force ``force`` [N] (1-D, sampled at ``fs`` [Hz], positive
    pushing the plate down) drives the plate on ``soil``; returns a dict of numpy arrays for ``keep`` (see
    ``DRIVEN_SERIES``) plus ``t`` [s], all sampled at t_k = k / fs (same length as ``force``).

    >>> import numpy as np, lfwd_jax as lf
    >>> t = np.arange(400) / 20e3
    >>> F = np.where(t < 0.016, 7070.0 * np.sin(np.pi * t / 0.016), 0.0)
    >>> out = lf.simulate_driven(lf.Cone(E_dyn=8e7), F, 20e3)
    >>> bool(out["zp"].max() > 0)
    True

    ``substeps`` per force interval defaults to the smallest with step <= 2e-5 s. ``device`` supplies the
    plate and guide-rod masses and the plate radius (the buffer and drop weight are not used). ``onset``
    [s after the first sample]: the impact, if known (the plate rests until then and the force's jump there
    is resolved inside its sample interval, :func:`onset_state`). ``interpolation``: ``"linear"`` joins the
    samples by straight lines; ``"cubic"`` by a cubic inside each stretch of samples above ``load_threshold``
    [N], with the uplift's kink located (:func:`cubic_nodes`), as the load-driven fit does: far closer
    to a smooth measured force (docs/driven.md). Raises ParameterError naming the field for invalid input
    (see :func:`check_driven_inputs`, ``driven.onset``, ``driven.interpolation``, ``driven.load_threshold``).
    """
    device = Device() if device is None else device
    arr, fs, substeps, keep = check_driven_inputs(soil, force, fs, device, substeps, keep)
    onset = check_onset(onset, arr.size, fs)
    if interpolation not in INTERPOLATIONS:
        raise ParameterError("driven.interpolation", f"must be one of {', '.join(INTERPOLATIONS)}, got {interpolation!r}")
    if isinstance(load_threshold, bool) or not isinstance(load_threshold, (int, float, np.integer, np.floating)) \
            or not np.isfinite(load_threshold):
        raise ParameterError("driven.load_threshold", f"must be a finite force in N, got {load_threshold!r}")
    out = run_driven(device, soil, jnp.asarray(arr), fs, substeps, keep, onset, interpolation, float(load_threshold))
    res = {k: np.asarray(v) for k, v in out.items()}
    res["t"] = np.arange(arr.size) / fs
    return res
