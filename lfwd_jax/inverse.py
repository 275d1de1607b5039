"""Back-calculation: fit soil (and device) parameters to a measured record, with honest uncertainty.

The model of a record
---------------------
A record samples a channel (plate acceleration by default) at t_k = t_start + k T. The impact happens at
an unknown time t_imp after the first sample; before it the plate is at rest. With k0 the first sample at
or after the impact and tau = t_start + k0 T - t_imp in [0, T), the simulation is started at the impact,
propagated exactly over tau in the contact-loading mode, then stepped with dt = T / q (q substeps per
sample, dt <= ``dt_max``) by the same scan as every simulation (:func:`lfwd_jax.solver.simulate_shifted`).
So the simulated channel falls exactly on the record's samples, and it is differentiable in t_imp. The
sensor adds a constant offset, fitted too, and, where the record or the user says so, the device's
band-limiting filter (:mod:`lfwd_jax.sensor`) is applied to the simulated signal before comparison; the
filter's free responses are then fitted along (linear coefficients: the state the device's filter had at
the segment's start, which holds a sensor offset that went through the filter, a decaying transient).
Several drops of one record can be fitted jointly: shared soil parameters, one impact time and offset per
drop. The linear saw-tooth model is translation invariant, so a drop that starts from the plastic state
the previous one left behaves as one from rest shifted by the permanent set, which the per-drop offset
absorbs (for the acceleration, velocity and force channels there is no shift at all).

The fit
-------
Unknowns u: positive parameters by their logarithm, Poisson's ratio by the logit of nu / 0.5, the impact
time(s) in seconds and the offset(s) in the channel's unit. Bounds clip u.
1. Global stage: a scrambled Halton design of ``starts`` soil vectors around the starting values (from the
   scenario, else from the record), simulated with ``jax.vmap`` in passes of ``PASS_ROWS``, a loop whose last
   pass simulates the costs at the parameters' bounds after step 2 (they flag a parameter the record cannot
   bound); the offset is profiled out, and each drop's impact time is taken at the best of whole-interval
   shifts of its first guess (``DESIGN_SHIFT_S``, earlier by a band limit's low-pass delay; the simulated
   channel shifted, no further simulation).
2. Local stage: Levenberg-Marquardt from the ``refine`` best starts at the first guess of the impact times
   and the ``refine`` best at their best shifts, stepped together, with Jacobians
   from ``jax.jacfwd`` through the simulation. The least-cost converged chain wins. Several independent
   chains from different basins guard against the traps a single local fit falls into (e.g. a near-field
   stiffness K_p several times too large); a chain that can no longer beat a converged one is dropped.
   The cost jumps where an impact time crosses a sample time (the acceleration jumps at impact), so after
   a step that crossed one was rejected, or at the first convergence, each impact time is confined to its
   sample interval, where the cost is smooth, and the neighbouring interval is tried once
   (:func:`_lm_chain`).
3. Uncertainty: Gauss-Newton covariance sigma^2 (J^T J)^-1 in u, with sigma^2 = SSR / (n - p) estimated
   from the residuals. A band-limited record's noise is modelled as the chain makes it: sensor noise through
   the filter plus independent noise after it, their variances from the residuals' restricted likelihood,
   which accounts for what the fit absorbs (:func:`noise_shape_likelihood`), and the covariance is the sandwich (J^T J)^-1 (a J^T R_f J + b J^T J)
   (J^T J)^-1. Otherwise, where the residuals are correlated (an autoregressive model of them, order chosen by
   BIC, :func:`residual_autocorrelation`: a systematic misfit), the sandwich
   sigma_c^2 (J^T J)^-1 J^T R J (J^T J)^-1. 95 % intervals are u +- t sd mapped back (so they stay positive),
   t Student's for the variance estimate's degrees of freedom (:func:`effective_dof`); the correlation matrix
   is that of u.
Stopping (MINPACK-like, per chain): relative cost decrease < ``ftol``, largest scaled step < ``xtol``
(1e-5 in log units for parameters, in samples for impact times), or scaled gradient < ``gtol``: converged
(on a velocity or displacement only where the undamped Gauss-Newton model promises less than ``GAIN_TOL``
of the cost more: a chain crawling along a curved valley passes those tests far from its minimum);
``max_iter`` reached or the damping grew without bound: not converged, reported as a failure.
An optional first-order stage with any optax optimiser (``first_order=optax.adam(1e-2)``, ``first_order_steps``) runs
before Levenberg-Marquardt, for users who prefer it on badly scaled problems: each chain's first steps in the
same loop, with the gradient J^T r of the Levenberg-Marquardt's own evaluation.
"""
from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import inspect
import math
import os
import statistics
import warnings
from functools import lru_cache, partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _programs
from ._io import CsvOutput, JsonOutput, json_number
from .api import check_inputs
from .constants import EVD_STRESS
from .device import Device
from .errors import ParameterError
from .sensor import BandLimit, band_corners, lowpass_delay, noise_autocorrelation
from .records import CHANNELS, DRIVEN_MIN_RATE_HZ, Record, RecordError, check_rate, detect_drops, read_record, si_column
from .soil import SOIL_MODELS, cone_stiffness
from .units import split_unit
from .solver import Options, _down, check_resolution, resolution_check, simulate_shifted
from .system import assemble

#: Default fitted parameters per soil model.
DEFAULT_FIT = {
    "cone": ("E_dyn",),
    "sawtooth": ("E_dyn_l", "E_dyn_u"),
    "nearfield": ("E_dyn", "K_p"),
    "sawtooth+nearfield": ("E_dyn_l", "E_dyn_u", "K_p"),
    "lumped": ("K", "C"),
}

#: Default bounds [SI] by parameter name (others: start / 1e3 .. start * 1e3).
BOUNDS = {
    "E_dyn": (1e6, 1e11), "E_dyn_l": (1e6, 1e11), "E_dyn_u": (1e6, 1e11),
    "K_p": (1e5, 1e12), "K": (1e5, 1e12), "C": (1e1, 1e8),
    "poisson": (1e-3, 0.499), "density": (500.0, 5000.0),
}

#: Half-width of the multi-start design box, as a factor on the start (log-uniform), by name.
DESIGN_FACTOR = {"E_dyn": 4.0, "E_dyn_l": 4.0, "E_dyn_u": 4.0, "K_p": 6.0, "K": 4.0, "C": 3.0}

#: JSON keys of a fit result (other tools rely on them).
RESULT_KEYS = ("parameters", "ci95", "correlation", "rms_residual_m_s2", "r_squared", "impact_time_s", "converged",
               "iterations", "warnings")

STOP_REASONS = ("running", "ftol: relative cost decrease below tolerance", "xtol: step below tolerance",
                "gtol: gradient below tolerance", "max_iter: iteration limit reached",
                "stalled: no step reduces the cost", "non-finite model output",
                "dropped: another chain converged lower than this one could reach")
_CONVERGED_CODES = (1, 2, 3)

Z95 = 1.959963984540054

#: Seconds of the record kept before the impact onset when a window is set (they pin down the offset).
PRE_WINDOW_S = 0.01

#: Near field stiffer than this multiple of the cone's loading stiffness needs steps <= STIFF_DT [s]: its
#: node reacts within microseconds, and the plate acceleration just after a switch is then only resolved
#: with fine steps (at 0.1 ms its error there reaches ~2 % of the peak for K_p = 250 K; tests/test_fit_modes.py).
STIFF_NEARFIELD = 50.0
STIFF_DT = 2e-5
#: The fit's largest simulation step [s] where ``dt_max`` is not given. A fit whose estimate then has a stiff
#: near field (above), or a soil the step does not resolve (:func:`lfwd_jax.solver.resolution_check`), is
#: fitted again with finer steps (:func:`_refit_step`).
DT_MAX = 1e-4
#: The smallest step [s] of such a refit (the smallest dt_max): a soil that needs finer steps keeps its warning.
MIN_DT = 1e-6

#: Seconds simulated beyond the window after the onset (the impact may precede the detected onset).
SIM_MARGIN_S = 0.003

#: Span [s] of the impact times that the multi-start design tries around each drop's first guess, as
#: (earlier, later): whole sampling intervals, by shifting each design row's simulated channel (no further
#: simulation). The guess assumes the 10 % crossing a few tenths of a ms after the impact; with a
#: precompressed buffer or a damped one the acceleration jumps there instead, and the chains then started
#: one or two intervals early and stayed there (E_dyn 13-15 % off, R^2 0.82; docs/fit.md). A band-limited
#: record's earlier span adds the low-pass's group delay (:meth:`Spec.time_shifts`).
DESIGN_SHIFT_S = (0.7e-3, 0.3e-3)


# ----------------------------------------------------------------------------------------------------------
# parameters


@dataclasses.dataclass(frozen=True)
class Param:
    """One fitted parameter: ``section`` ("soil" or "device"), field ``name``, transform, bounds."""

    section: str
    name: str
    transform: str  # "log" or "logit_half"
    low: float
    high: float

    def encode(self, x):
        x = np.asarray(x, float)
        if self.transform == "logit_half":
            p = x / 0.5
            return np.log(p / (1 - p))
        return np.log(x)

    def decode(self, u):
        if self.transform == "logit_half":
            return 0.5 * jax.nn.sigmoid(u)
        return jnp.exp(u)


def _numeric_fields(obj) -> tuple:
    return tuple(n for n in type(obj)._data_fields)


def resolve_parameters(names, soil, device, bounds: dict | None = None) -> tuple:
    """Param specs for ``names`` ("E_dyn_l", "soil.K_p", "device.drop_height"), validated against the models."""
    bounds = dict(bounds or {})
    if isinstance(names, str):
        names = [n for n in names.split(",")]
    names = [n.strip() for n in names]
    if not names or any(not n for n in names):
        raise ParameterError("parameters", "must be a comma-separated list of parameter names, e.g. E_dyn_l,E_dyn_u,K_p")
    soil_fields, dev_fields = _numeric_fields(soil), _numeric_fields(device)
    out, seen = [], set()
    for raw in names:
        section, _, name = raw.rpartition(".")
        if section and section not in ("soil", "device"):
            raise ParameterError("parameters", f"unknown section in {raw!r}; use soil.<name> or device.<name>")
        if not section:
            section = "soil" if name in soil_fields else "device" if name in dev_fields else ""
        if section == "soil" and name not in soil_fields or section == "" and name in _all_soil_fields():
            raise ParameterError(
                "parameters", f"soil model {soil.name!r} has no parameter {name!r} (it has: {', '.join(soil_fields) or 'none'})")
        if section == "device" and name not in dev_fields or not section:
            allowed = ", ".join(soil_fields + dev_fields)
            raise ParameterError("parameters", f"unknown parameter {raw!r}; allowed: {allowed}")
        if (section, name) in seen:
            raise ParameterError("parameters", f"parameter {name!r} is listed twice")
        seen.add((section, name))
        start = float(getattr(soil if section == "soil" else device, name))
        transform = "logit_half" if name == "poisson" else "log"
        lo, hi = BOUNDS.get(name, (start / 1e3, start * 1e3))
        if name in bounds:
            lo, hi = bounds.pop(name)
        if transform == "log" and start <= 0:
            raise ParameterError(f"{section}.{name}", f"cannot be fitted from the start value {start:g}: give a positive start")
        if not (lo < hi) or (transform == "log" and lo <= 0) or (transform == "logit_half" and not 0 < lo < hi < 0.5):
            raise ParameterError(f"bounds.{name}", f"must be low < high (positive; Poisson's ratio in (0, 0.5)), got {lo!r}, {hi!r}")
        if not lo <= start <= hi:
            raise ParameterError(f"{section}.{name}", f"start value {start:g} lies outside the bounds [{lo:g}, {hi:g}]")
        out.append(Param(section, name, transform, float(lo), float(hi)))
    if bounds:
        raise ParameterError("bounds", f"names parameters that are not fitted: {', '.join(bounds)}")
    return tuple(out)


def _all_soil_fields():
    return sorted({f for cls in SOIL_MODELS.values() for f in cls._data_fields})


def _with_values(obj, changes: dict):
    """A copy of a pytree dataclass with some leaves replaced (no validation: values may be traced)."""
    leaves = {n: getattr(obj, n) for n in type(obj)._data_fields}
    leaves.update(changes)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(obj), [leaves[n] for n in type(obj)._data_fields])


# ----------------------------------------------------------------------------------------------------------
# the model of a record


@dataclasses.dataclass(frozen=True)
class Spec:
    """Everything static about a fit (shapes, channel, filter, settings): the jit cache key."""

    params: tuple
    n: int  # samples per drop segment (padded)
    sim_len: int  # samples simulated after the impact (the window's pre-impact part needs none)
    drops: int
    T: float  # sampling interval [s]
    q: int  # substeps per sample
    band: tuple | None
    band_order: int
    starts: int
    refine: int
    first_order: object = None
    first_order_steps: int = 0
    driven: bool = False  # load-driven mode: the record's buffer force drives the plate from the fitted impact
    substeps: int = 1  # steps per sample in the load-driven mode

    @property
    def n_theta(self) -> int:
        return len(self.params)

    @property
    def n_time(self) -> int:
        """Number of fitted impact times: one per drop (in the load-driven mode the onset of the force)."""
        return self.drops

    @property
    def n_free(self) -> int:
        """Free responses of the modelled filter per drop (its internal states: ``band_order`` per corner)."""
        return self.free_basis().shape[0]

    @property
    def n_u(self) -> int:
        return self.n_theta + self.n_time + self.drops * (1 + self.n_free)

    def scale(self):
        """Step scale of the unknowns for the xtol test: 1 for parameters, offsets and the filter's start
        state, T for impact times."""
        return jnp.concatenate([jnp.ones(self.n_theta), jnp.full(self.n_time, self.T),
                                jnp.ones(self.drops * (1 + self.n_free))])

    def free_basis(self) -> np.ndarray:
        """(n_free, n): the modelled filter's free responses from each drop segment's first sample
        (:func:`lfwd_jax.sensor.free_responses`), each scaled to a largest value of 1. Their coefficients
        are fitted with the offset: the filter's state at the segment's start, which holds a sensor offset
        that went through the filter and whatever came before the segment."""
        return _free_basis(self.T, self.band, self.band_order, self.n)

    def linear_basis(self) -> np.ndarray:
        """(1 + n_free, n): the functions the model is linear in, per drop: the offset's constant, then
        :meth:`free_basis`."""
        return np.concatenate([np.ones((1, self.n)), self.free_basis()])

    @property
    def step(self) -> float:
        """The simulation step [s]: T / q, or T / substeps in the load-driven mode."""
        return self.T / (self.substeps if self.driven else self.q)

    def options(self) -> Options:
        return Options(dt=self.T / self.q, duration=(self.sim_len - 1) * self.T)

    def time_shifts(self) -> np.ndarray:
        """Whole sampling intervals by which the design shifts the impact times from the first guess
        (:data:`DESIGN_SHIFT_S`, one interval more on the later side; earlier by the band limit's low-pass
        group delay too, :func:`lfwd_jax.sensor.lowpass_delay`). None in the load-driven mode: there
        the force record fixes the time axis, so a shifted onset is not a shifted prediction, and its first
        guess comes from the force itself."""
        if self.driven:
            return np.zeros(1, int)
        early, late = DESIGN_SHIFT_S
        if self.band is not None and self.band[1] is not None:
            # the low-pass delays the record's crossing, and the guess, by about its group delay
            early += lowpass_delay(1.0 / self.T, self.band[1], self.band_order)
        return np.arange(-math.ceil(early / self.T - 1e-9), math.ceil(late / self.T - 1e-9) + 2)


@lru_cache(maxsize=32)
def _free_basis(T, band, order, n):
    if band is None:
        return np.zeros((0, n))
    from .sensor import BandLimit, free_responses

    B = free_responses(1.0 / T, BandLimit(low_hz=band[0], high_hz=band[1], order=order), n)
    return B / np.maximum(np.max(np.abs(B), axis=1, keepdims=True), 1e-300)


def _models(spec: Spec, theta, soil, device):
    soil_ch, dev_ch = {}, {}
    for p, u in zip(spec.params, theta):
        (soil_ch if p.section == "soil" else dev_ch)[p.name] = p.decode(u)
    return _with_values(soil, soil_ch), _with_values(device, dev_ch)


#: The fitted model's test figures (FitResult.evaluation): one drop from rest, simulated at this step [s] over
#: this record length [s] (run's default length; at 2e-5 s s_max is within about 1e-10 of the reference
#: solver, docs/accuracy.md).
EVALUATION_DT = 2e-5
EVALUATION_DURATION = 0.06

#: Step [in the fitted unknowns: log of a parameter, logit of 2 nu] of the central differences that give the
#: figures' sensitivities for their intervals. Differences, not forward-mode derivatives: at XLA's default
#: level the vmapped forward program of the 2 P + 1 points took 5.0 s to trace and compile, a jvp through it
#: 15.4 s (a /tmp probe on the 2-core host; the two agreed to 1e-9). At LLVM level 0, as compiled here, the
#: first evaluation of a process takes about 4 s.
EVALUATION_STEP = 1e-4

#: Figures of FitResult.evaluation: the names of the evaluation's columns (evaluate.EVALUATION_KEYS).
EVALUATION_FIGURES = ("s_max_mm", "Evd_MN_m2", "s_over_v_ms")

_EVALUATION_PROGRAMS: dict = {}


def _evaluation_program(params: tuple, soil, device):
    """The compiled figures of :data:`EVALUATION_FIGURES` (their logarithms) at a stack of points (k, P) of the
    fitted unknowns: one drop from rest of the model, ``run_reduced`` at EVALUATION_DT. Compiled once per
    parameter set and model structure, at LLVM level 0 on a CPU (a small program whose compile is its cost)."""
    key = (params, jax.tree_util.tree_structure((soil, device)), EVALUATION_DT, EVALUATION_DURATION)
    if key not in _EVALUATION_PROGRAMS:
        from .api import run_reduced

        options = Options(dt=EVALUATION_DT, duration=EVALUATION_DURATION, drops=1)

        def figures(thetas, soil, device):
            def one(theta):
                ch = {"soil": {}, "device": {}}
                for p, u in zip(params, theta):
                    ch[p.section][p.name] = p.decode(u)
                s, d = _with_values(soil, ch["soil"]), _with_values(device, ch["device"])
                fig = run_reduced(d, s, options)
                return jnp.log(jnp.stack([fig[k][0] for k in EVALUATION_FIGURES]))
            return jax.vmap(one)(thetas)

        thetas = jnp.zeros((2 * len(params) + 1, len(params)))
        level0 = {"xla_backend_optimization_level": 0} if jax.default_backend() == "cpu" else None
        args = (thetas, soil, device)
        program = _programs.cached("fit_evaluation", figures, repr(key[0::2]), args, level0)
        if program is None:
            program = jax.jit(figures).lower(*args).compile(level0)
        _EVALUATION_PROGRAMS[key] = program
    return _EVALUATION_PROGRAMS[key]


def fit_evaluation(params: tuple, u, cov, t95: float, soil, device) -> dict | None:
    """The standard test's figures of the fitted model, with 95 % intervals: s_max_mm, Evd_MN_m2 and
    s_over_v_ms of one drop from rest (the saw-tooth soil is the same at every drop from rest, eq 7), at the
    fitted unknowns ``u`` (P,). The intervals are the delta method in the logarithm of each figure:
    ln x +- t95 sd, sd^2 = g^T cov g, g = d ln x / du by central differences (EVALUATION_STEP), mapped back,
    so they are positive and slightly asymmetric as the parameters' are. Returns a dict of the figures and
    ``ci95`` {figure: [low, high]}, or None where the model gives no finite figures."""
    u = np.asarray(u, float)
    P = len(params)
    h = EVALUATION_STEP
    thetas = np.vstack([u[None], u + h * np.eye(P), u - h * np.eye(P)]) if P else u[None]
    if P:
        lo = np.array([p.encode(p.low) for p in params])
        hi = np.array([p.encode(p.high) for p in params])
        thetas = np.clip(thetas, lo, hi)  # a parameter at its bound: a one-sided difference
    try:
        logs = np.asarray(_evaluation_program(tuple(params), soil, device)(jnp.asarray(thetas), soil, device))
    except ParameterError:
        return None
    if not np.all(np.isfinite(logs)):
        return None
    if P:
        width = (thetas[1:P + 1] - thetas[P + 1:]).diagonal()
        g = (logs[1:P + 1] - logs[P + 1:]) / np.where(width > 0, width, np.inf)[:, None]  # (P, figures)
        sd = np.sqrt(np.maximum(np.einsum("if,ij,jf->f", g, np.asarray(cov, float), g), 0.0))
    else:
        sd = np.zeros(len(EVALUATION_FIGURES))
    out = {k: float(np.exp(logs[0, i])) for i, k in enumerate(EVALUATION_FIGURES)}
    out["ci95"] = {k: [float(np.exp(logs[0, i] - t95 * sd[i])), float(np.exp(logs[0, i] + t95 * sd[i]))]
                   for i, k in enumerate(EVALUATION_FIGURES)}
    return out


#: The record column that drives the plate in the load-driven mode.
DRIVING_CHANNEL = "buffer_force_N"

#: Simulated series of the channels, in the order of the traced channel index (one compiled fit serves all).
SIM_SERIES = ("ap", "vp", "zp", "Fb")


#: A sample closer than this [samples] to the simulated precompression stop is weighted down in the cost.
STOP_ZONE = 0.25


def _stop_weight(t_sep, z0pre, n, k0, T):
    """Square-root weights (n,) of the samples: 1, except for the sample nearest the first uplift where the
    buffer is precompressed (the stop of eq 17: the buffer force, and the plate acceleration, jump there).

    As the stop crosses a sample time, that sample changes from the contact to the flight value, so a plain
    cost jumps, and a chain ends in the basin where the stop sits on the wrong side of a sample (a random
    sweep found moduli 1-3 % off and twice the noise in the residuals for impacts on a sample time). The
    nearest sample's residual is scaled by min(distance / STOP_ZONE, 1) (distance in samples): the cost is
    continuous there, and the weight is 1 again a quarter sample away. ``t_sep`` is the stop's time after
    the first simulated sample (NaN without an uplift); ``k0`` that sample's index.
    """
    x = t_sep / T
    ok = jnp.isfinite(x) & (z0pre > 0)
    x = jnp.where(ok, x, 0.0)
    j_stop = jax.lax.stop_gradient(jnp.round(x))
    w = jnp.clip(jnp.abs(x - j_stop) / STOP_ZONE, 0.0, 1.0)
    j = jnp.arange(n) - k0.astype(jnp.int32)
    return jnp.where(ok & (j == j_stop.astype(jnp.int32)), w, 1.0)


def _predict_drops(spec: Spec, theta, t_imp, soil, device, chan, force=None, load=None):
    """Simulated channel ``SIM_SERIES[chan]`` at the record's samples, (drops, n), without offset, and the
    samples' square-root weights (drops, n) (:func:`_stop_weight`).

    In the load-driven mode ``force`` (drops, n) drives the plate from the onset ``t_imp``
    (:func:`lfwd_jax.driven.run_driven`, its cubic interpolation with the samples above ``load`` (drops,)
    taken as loaded; all weights 1).
    """
    soil, device = _models(spec, theta, soil, device)
    if spec.driven:
        from .driven import run_driven

        def driven_one(F, t, level):
            out = run_driven(device, soil, F, 1.0 / spec.T, spec.substeps, ("ap", "vp", "zp"), onset=t,
                             interpolation="cubic", load_threshold=level)
            pred = jnp.stack([out["ap"], out["vp"], out["zp"], 0.0 * out["zp"]])[chan]
            return _band(spec, pred)

        pred = jax.vmap(driven_one)(force, t_imp, load)
        return pred, jnp.ones_like(pred)
    system = assemble(device, soil.coefficients(device.plate_radius))
    opts = spec.options()
    T = spec.T

    def one(t):
        # first sample strictly after the impact: tau in (0, T], so d tau / d t_imp = -1 everywhere
        k0 = jnp.maximum(jnp.floor(jax.lax.stop_gradient(t) / T) + 1.0, 0.0)
        tau = k0 * T - t
        out = simulate_shifted(system, opts, tau, keep=SIM_SERIES + ("t_sep",))
        sim = jnp.stack([out[k] for k in SIM_SERIES])[chan][:: spec.q]
        j = jnp.arange(spec.n) - k0.astype(jnp.int32)
        # after the simulated span the plate is at rest: hold the last value
        pred = jnp.where(j >= 0, sim[jnp.clip(j, 0, spec.sim_len - 1)], 0.0)
        return _band(spec, pred), _stop_weight(out["t_sep"][-1], system.z0pre, spec.n, k0, T)

    if spec.drops == 1:  # no vmap of one: each batching level traces the scan's body again (_residuals_and_jacobians)
        return jax.tree.map(lambda x: x[None], one(t_imp[0]))
    return jax.vmap(one)(t_imp)


def _band(spec: Spec, pred):
    """The device's band-limiting filter applied to a simulated channel, if the fit models it."""
    if spec.band is None:
        return pred
    from .sensor import BandLimit, band_limit

    return band_limit(pred, 1.0 / spec.T, BandLimit(low_hz=spec.band[0], high_hz=spec.band[1], order=spec.band_order))


def _split_u(spec: Spec, u):
    """(parameters, impact times, offsets (D,), the filter's start states (D, n_free)) of u."""
    P, D, Dt, K = spec.n_theta, spec.drops, spec.n_time, spec.n_free
    a = P + Dt + D
    return u[:P], u[P:P + Dt], u[P + Dt:a], u[a:a + D * K].reshape(D, K)


def _residual_parts(spec: Spec, u, obs, soil, device):
    """The masked residual (model - data) over all drops and the samples' square-root weights, flattened.
    The model is the simulated channel (through the filter, if modelled) plus the offset and, with a
    filter, the free response of its state at the segment's start (:meth:`Spec.free_basis`)."""
    theta, t_imp, _, _ = _split_u(spec, u)
    pred, sw = _predict_drops(spec, theta, t_imp, soil, device, obs["chan"], obs["force"], obs["load"])
    return _residual_of(spec, u, pred, sw, obs)


def _residual_of(spec: Spec, u, pred, sw, obs):
    """:func:`_residual_parts` from the simulated channel ``pred`` and weights ``sw`` at u (both (drops, n))."""
    _, _, off, free = _split_u(spec, u)
    model = pred + jnp.concatenate([off[:, None], free], axis=1) @ jnp.asarray(spec.linear_basis())
    return jnp.where(obs["mask"], model - obs["data"], 0.0).ravel(), sw.ravel()


def _residual(spec: Spec, u, obs, soil, device):
    """Weighted masked residual (model - data) over all drops, flattened; ``obs`` holds data, mask, chan, tol.
    The weights are 1 except next to a precompression stop (:func:`_stop_weight`)."""
    r, sw = _residual_parts(spec, u, obs, soil, device)
    return sw * r


def _residual_and_jacobian(spec: Spec, u, obs, soil, device):
    """r (m,) and J (m, n_u) at u (n_u,): :func:`_residuals_and_jacobians` of one point."""
    return jax.tree.map(lambda x: x[0], _residuals_and_jacobians(spec, u[None], obs, soil, device))


def _residuals_and_jacobians(spec: Spec, U, obs, soil, device):
    """r (C, m) and J (C, m, n_u) at the C points U (C, n_u): forward mode over the parameters and impact
    times; the columns of the offsets and the filter's start states are exact (the model is linear in them).

    This is ``jax.jacfwd`` with the primal batched along with the tangents (each of the P + D tangent lanes
    recomputes the primal): every operation of the step then has the same batched shape and XLA fuses the
    tangent program as well as the forward one. The plain jacfwd (unbatched primal, batched tangents) gives
    the same numbers but costs more: measured with benchmarks/fit.py (200 records) 46 ms per record and a 39 s
    first call, against 23-27 ms and 22 s this way. The lanes of all C points are one vmap (C (P + D) lanes),
    not a vmap over the points of a vmap over their lanes: every batching level traces the simulation's scan
    again. With it and one drop simulated without a vmap (:func:`_predict_drops`), the whole fit of a 5 kHz
    record traced in 5.8-6.3 instead of 7.9-8.5 s and XLA compiled it in 13.1-13.4 instead of 15.4-16.4 s,
    the same optimum (a /tmp probe, both versions alternated three times in fresh processes, 2026-12-25).
    """
    D, n = spec.drops, spec.n
    k = spec.n_theta + spec.n_time
    C = U.shape[0]

    def lane(uu, e):  # the weighted residual, and the weights (their tangents are not used)
        def f(v):
            r_plain, sw = _residual_parts(spec, jnp.concatenate([v, uu[k:]]), obs, soil, device)
            return jnp.concatenate([sw * r_plain, sw])

        return jax.jvp(f, (uu[:k],), (e,))

    out, tangents = jax.vmap(lane)(jnp.repeat(U, k, axis=0), jnp.tile(jnp.eye(k, dtype=U.dtype), (C, 1)))
    out, tangents = out.reshape(C, k, -1)[:, 0], tangents.reshape(C, k, -1)
    m = D * n
    basis = jnp.asarray(spec.linear_basis())

    def assemble_one(out_c, J_lanes):
        r, sw, J1 = out_c[:m], out_c[m:], J_lanes[:, :m].T
        # d r / d (offset, start state) of drop d: the weighted, masked basis functions on that drop's rows
        own = (obs["mask"] * sw.reshape(D, n)).astype(r.dtype)[:, :, None, None] * jnp.eye(D)[:, None, :, None]
        cols = own * basis.T[None, :, None, :]  # (D, n, D, 1 + n_free)
        linear = jnp.concatenate([cols[..., 0].reshape(m, D), cols[..., 1:].reshape(m, D * spec.n_free)], axis=1)
        return r, jnp.concatenate([J1, linear], axis=1)

    return jax.vmap(assemble_one)(out, tangents)


#: Impact times are kept this fraction of a sample inside their sample interval once it is fixed, so that the
#: first simulated sample k0 = floor(t / T) + 1 is unambiguous (tau = k0 T - t in [EDGE T, (1 - EDGE) T]).
EDGE = 1e-7

#: A converged impact time this close to an edge of its sample interval [samples] is tried across that edge:
#: 0.5, every one (at 0.25, chains on band-limited records that ended 0.3 samples inside the wrong interval
#: kept moduli 4-13 % off; docs/fit.md).
TRIAL_ZONE = 0.5

#: On a channel whose cost is continuous in the impact times (velocity, displacement), a chain's stop tests
#: count only where the undamped Gauss-Newton optimum of its local linear model (within the box) lies less
#: than this fraction of the cost below it (:func:`_lm_chain`).
GAIN_TOL = 1e-3


def _lm_chain(spec: Spec, obs, soil, device, lo, hi):
    """One Levenberg-Marquardt chain as a :class:`_Chain`: functions on a state dict (code 0: running), and the
    number of valid samples.

    Bounds are handled by projection with an active set (a variable at a bound whose gradient points out of
    the box leaves the step). The impact times need more care: the first simulated sample changes when an
    impact time crosses a sample time, so the cost jumps there (by the acceleration jump (k z0pre + c v1)/M at
    impact, often tens of noise sd). A plain LM then zig-zags towards such an edge for tens of iterations, or
    stops in the wrong sample interval. So each impact time starts free; once a rejected step crossed a
    sample time (or at the first convergence) every impact time is confined to its current sample interval,
    where the cost is smooth. After convergence each drop's impact time is tried once in the neighbouring
    interval across its nearer edge if it lies within ``TRIAL_ZONE`` of it (walking on while that lowers the
    cost and the time lies within ``TRIAL_ZONE`` of the far edge); a trial whose Gauss-Newton prediction
    cannot beat the best cost is dropped after one evaluation, or after ``DROP_PATIENCE`` iterations in a row
    in which it cannot. Also where a rejected step had crossed that edge: the point that step reached was
    worse, the interval's minimum need not be (until 2026-12-24 such trials were not made, and a 2 kHz
    record's chains stopped at an interval's edge half a sample from the minimum beyond it, R^2 0.99964);
    but such a trial does not walk on (walking, chains converged six intervals late took 30 iterations per
    interval back, and the batch waited for them).
    Velocity and displacement records have no such jump (v has a kink at the impact, z not even that): their
    impact times are never confined, and not tried across edges. Confined, a chain started 3 samples early
    on a 2 kHz velocity record stopped in a wrong interval with the moduli 5-7 std off (docs/fit.md).
    The load-driven mode's onsets are not tried across edges either: each is bounded to the one interval its
    force record allows (:func:`prepare`).
    """
    m_valid = jnp.sum(obs["mask"])
    scale = spec.scale()
    P, Dt, T = spec.n_theta, spec.n_time, spec.T
    ftol, xtol, gtol, max_iter = obs["tol"][0], obs["tol"][1], obs["tol"][2], obs["tol"][3]
    t_sl = slice(P, P + Dt)
    # velocity and displacement have no jump at the impact (the acceleration's jump makes a kink in v and
    # nothing in z): their cost is continuous in the impact times, which stay free (no intervals, no trials)
    continuous = jnp.isin(obs["chan"], jnp.asarray([SIM_SERIES.index("vp"), SIM_SERIES.index("zp")]))
    # the load-driven mode's onsets are bounded to their one possible interval (prepare): a trial across an
    # edge would be clipped back into it
    no_trials = continuous | spec.driven
    first_order = spec.first_order is not None and spec.first_order_steps > 0
    if first_order:
        import optax

    def checked(r, J):
        cost = 0.5 * jnp.sum(r * r)
        ok = jnp.isfinite(cost) & jnp.all(jnp.isfinite(J))
        return jnp.where(ok, cost, jnp.inf), jnp.where(ok, J, 0.0), jnp.where(ok, r, 0.0)

    def evaluate_many(U):
        """(cost, J, r) of each row of U (C, n_u): the chains' evaluations in one program (see body)."""
        return jax.vmap(checked)(*_residuals_and_jacobians(spec, U, obs, soil, device))

    def interval(u):
        """Sample index k0 of the interval each impact time lies in: t in ((k0 - 1) T, k0 T]."""
        return jnp.floor(u[t_sl] / T) + 1.0

    def box(u, locked):
        if not Dt:
            return lo, hi
        k0 = interval(u)
        lo_t = jnp.where(locked, jnp.maximum((k0 - 1.0 + EDGE) * T, lo[t_sl]), lo[t_sl])
        hi_t = jnp.where(locked, jnp.minimum((k0 - EDGE) * T, hi[t_sl]), hi[t_sl])
        return lo.at[t_sl].set(lo_t), hi.at[t_sl].set(hi_t)

    def free_of(u, g, lo_b, hi_b):
        """Variables not held at a bound of the box by a gradient pointing out of it (the active set)."""
        return ~(((u <= lo_b) & (g > 0)) | ((u >= hi_b) & (g < 0)))

    def gauss_newton(J, r, free, lam):
        """Damped step on the free variables, and the gradient and Hessian."""
        g = J.T @ r
        H = J.T @ J
        dH = jnp.maximum(jnp.diag(H), 1e-300)
        both = free[:, None] & free[None, :]
        A = jnp.where(both, H + lam * jnp.diag(dH), 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
        delta = -jnp.linalg.solve(A, jnp.where(free, g, 0.0))
        return jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0), g, H, dH

    def gn_optimum(u, locked, J, r, cost):
        """The cost at the optimum of the local linear model within the box (undamped Gauss-Newton)."""
        lo_b, hi_b = box(u, locked)
        g = J.T @ r
        d, _, H, _ = gauss_newton(J, r, free_of(u, g, lo_b, hi_b), 1e-9)
        return cost + g @ d + 0.5 * d @ (H @ d)

    def switch_to(u, d, direction):
        """u with the impact time of drop d moved just across the edge of its interval in ``direction``."""
        k0 = interval(u)[d]
        t_new = jnp.where(direction > 0, (k0 + EDGE) * T, (k0 - 1.0 - EDGE) * T)
        t_new = jnp.clip(t_new, lo[P + d], hi[P + d])
        return u.at[P + d].set(t_new)

    def propose(st):
        """The point a chain evaluates next (``u_eval``), with what :func:`finish` needs of the step to it."""
        J, r, u = st["J"], st["r"], st["u"]
        lo_b, hi_b = box(u, st["locked"])
        free = free_of(u, J.T @ r, lo_b, hi_b)
        delta, g, H, dH = gauss_newton(J, r, free, st["lam"])
        u_lm = jnp.clip(u + delta, lo_b, hi_b)
        pending, fresh = st["pending"], st["fresh"]
        jump = pending | fresh  # evaluate u_next, not a step: a trial's start, or the chain's own start
        u_eval = jnp.where(jump, st["u_next"], u_lm)
        if first_order:
            # the optional optax stage: after the start's evaluation, first_order_steps updates of the optimiser
            # on the cost scaled by the start's (in the variables u / scale), its gradient J^T r from the same
            # evaluation as the Levenberg-Marquardt steps (one copy of the simulation for both stages)
            fo_step = (st["fo_left"] > 0) & ~fresh
            x = u / scale
            g_x = scale * (J.T @ r) / jnp.maximum(st["c0"], 1e-300)
            upd, fo_state = spec.first_order.update(jnp.where(jnp.isfinite(g_x), g_x, 0.0), st["fo_state"], x)
            u_fo = jnp.clip(optax.apply_updates(x, upd), lo / scale, hi / scale) * scale
            u_eval = jnp.where(fo_step, u_fo, u_eval)
        else:
            fo_step = jnp.asarray(False)
        to = dict(u_lm=u_lm, u_eval=u_eval, g=g, H=H, dH=dH, free=free, jump=jump, fo_step=fo_step)
        if first_order:
            to["fo_state"] = fo_state
        return to

    def finish(st, step_to, evaluation):
        """The chain's state after the evaluation (cost, J, r) of ``propose(st)["u_eval"]``."""
        cost_new, J_new, r_new = evaluation
        J, r, u = st["J"], st["r"], st["u"]
        u_lm, u_eval, g, H, dH = (step_to[k] for k in ("u_lm", "u_eval", "g", "H", "dH"))
        free, jump, fo_step = step_to["free"], step_to["jump"], step_to["fo_step"]
        pending, fresh = st["pending"], st["fresh"]
        fo_state = step_to.get("fo_state")
        bad_start = fresh & ~jnp.isfinite(cost_new)
        step = u_lm - u
        predicted = -(g @ step + 0.5 * step @ (H @ step))
        actual = st["cost"] - cost_new
        rho = actual / jnp.where(predicted > 0, predicted, 1e-300)
        accept = jump | ((actual > 0) & jnp.isfinite(cost_new)) | (fo_step & jnp.isfinite(cost_new))
        lam_acc = st["lam"] * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam = jnp.where(jump | fo_step, 1e-3, jnp.where(accept, lam_acc, st["lam"] * st["nu"]))
        nu = jnp.where(accept, 2.0, st["nu"] * 2.0)
        it = st["it"] + jnp.where(fresh | fo_step, 0, 1)  # the start's evaluation and the optax updates are none
        small_f = accept & (actual <= ftol * cost_new)
        small_x = jnp.max(jnp.abs(step) / scale) <= xtol
        gnorm = jnp.max(jnp.where(free, jnp.abs(g) / jnp.sqrt(dH), 0.0)) / jnp.sqrt(jnp.maximum(2.0 * st["cost"], 1e-300))
        code = jnp.where(gnorm <= gtol, 3, jnp.where(small_x & (accept | (lam > 1e10)), 2, jnp.where(small_f, 1, 0)))
        cur = dict(u=jnp.where(accept, u_eval, u), cost=jnp.where(accept, cost_new, st["cost"]),
                   J=jnp.where(accept, J_new, J), r=jnp.where(accept, r_new, r))
        # the tests above also pass where the damped steps crawl along a curved valley (a small decrease, a
        # small step, a small gradient), far from its minimum: there the undamped Gauss-Newton model still
        # promises most of the cost (0.92-0.99 on 2 kHz velocity records stopped at R^2 0.987, against 1e-10
        # at their minimum; docs/fit.md). Where the cost is continuous in the impact times a chain stops only
        # where that promise is small. Not for the acceleration: its chains meet the jumps at the sample times
        # (and kinks next to them), where they stopped by these tests and the trial across the edge below
        # found the minimum; held on, they stalled there instead (two of 90 band-limited records, /tmp sweep)
        gain = cur["cost"] - gn_optimum(cur["u"], st["locked"], cur["J"], cur["r"], cur["cost"])
        code = jnp.where(~continuous | (gain <= GAIN_TOL * cur["cost"]), code, 0)
        code = jnp.where((code == 0) & (lam > 1e16), 5, code)
        code = jnp.where(jump | fo_step, jnp.where(bad_start, 6, 0), code)  # 6: no finite cost at the start
        new = dict(st, **cur, lam=lam, nu=nu, it=it, code=code, pending=jnp.asarray(False), fresh=jnp.asarray(False))
        if first_order:  # an update to a non-finite cost ends the optax stage where it was
            new.update(fo_state=jax.tree.map(lambda a, b: jnp.where(fo_step, a, b), fo_state, st["fo_state"]),
                       fo_left=jnp.where(fo_step, jnp.where(accept, st["fo_left"] - 1, 0), st["fo_left"]),
                       c0=jnp.where(fresh, cost_new, st["c0"]))
        lm_step = ~jump & ~fo_step
        if not Dt:
            new["code"] = jnp.where((code == 0) & (it >= max_iter), 4, code)
            return new
        # a rejected step that crossed a sample time: confine the impact times to their intervals from now on
        crossed = jnp.any(interval(u_lm) != interval(u))
        new["locked"] = (st["locked"] | (lm_step & ~accept & crossed) | pending) & ~continuous
        # remember, per drop, the edge such a rejected step crossed: a trial across it is made, but not walked on
        side = jnp.sign(interval(u_lm) - interval(u))
        new["rejected_side"] = jnp.where(lm_step & ~accept & ~st["locked"] & (side != 0), side, st["rejected_side"])
        # a trial in the neighbouring interval whose Gauss-Newton optimum cannot beat the best: drop it
        # a trial in the neighbouring interval whose Gauss-Newton optimum stays above the best for DROP_PATIENCE
        # iterations: leave it too (such trials crawled on for 100-170 iterations and ended higher; sweep)
        behind_best = st["trial"] & ~pending & (cur["cost"] - gain >= st["best"]["cost"])
        new["trial_behind"] = jnp.where(behind_best, st["trial_behind"] + 1, 0)
        hopeless = ((pending & (gn_optimum(u_eval, True, J_new, r_new, cost_new) >= st["best"]["cost"]))
                    | (new["trial_behind"] >= DROP_PATIENCE))
        done_here = (code > 0) | hopeless  # this chain position has converged (or stalled, or is abandoned)
        best = st["best"]
        better = (code > 0) & (code < 4) & (cur["cost"] < best["cost"])
        # 5 (stalled) keeps the best of the converged positions; a first stall still counts as a result
        take = better | ((code > 0) & ~jnp.isfinite(best["cost"]))
        best_new = jax.tree.map(lambda a, b: jnp.where(take, a, b), dict(cur, code=code), best)
        # where next: walk on (trial improved and the time sits at the far edge), next drop, or stop
        d = st["cursor"]
        t_d = cur["u"][P + d]
        k0_d = jnp.floor(t_d / T) + 1.0
        # walk on where the improved trial's time lies within TRIAL_ZONE of the far edge: the optimum in a wrong
        # interval need not sit at its edge (a jump at the impact from a precompressed buffer, and a modulus
        # that shifts the pulse: one interval early at 0.69 of it, E_dyn 13 % low; docs/fit.md)
        at_far = jnp.where(st["direction"] > 0, t_d >= (k0_d - TRIAL_ZONE) * T, t_d <= (k0_d - 1.0 + TRIAL_ZONE) * T)
        walk = st["trial"] & better & at_far & ~st["across_rejected"]
        cursor = jnp.where(st["trial"] & ~walk, d + 1, d)
        # restart from the best position (a failed trial returns there)
        u_base = jnp.where(walk | ~st["trial"], cur["u"], best_new["u"])
        # the next drop to try: the walking one, else the first from the cursor whose impact time lies within
        # TRIAL_ZONE samples of an edge (in the wrong interval the fit pulls the time to the edge, as close as it
        # can get to the jump it cannot place)
        frac = u_base[t_sl] / T - jnp.floor(u_base[t_sl] / T)
        nearer_side = jnp.where(frac > 0.5, 1.0, -1.0)
        candidate = (jnp.minimum(frac, 1.0 - frac) < TRIAL_ZONE) & (jnp.arange(Dt) >= cursor) & ~no_trials
        cursor = jnp.where(walk, d, jnp.where(jnp.any(candidate), jnp.argmax(candidate), Dt))
        next_d = jnp.minimum(cursor, Dt - 1)
        direction = jnp.where(walk, st["direction"], nearer_side[next_d])
        across_rejected = jnp.where(walk, st["across_rejected"], direction == new["rejected_side"][next_d])
        go = done_here & (cursor < Dt) & (it < max_iter) & ~bad_start
        stop = done_here & ~go
        restore = done_here & st["trial"] & ~walk  # leave the failed trial: back to the best position
        for k in ("u", "cost", "J", "r"):
            new[k] = jnp.where(restore | stop, best_new[k], new[k])
        new.update(best=best_new, cursor=jnp.where(done_here, cursor, d),
                   direction=jnp.where(go, direction, st["direction"]), trial=jnp.where(done_here, go, st["trial"]),
                   across_rejected=jnp.where(go, across_rejected, st["across_rejected"]),
                   pending=go,
                   u_next=jnp.where(go, switch_to(u_base, next_d, direction), st["u_next"]))
        final_code = jnp.where(jnp.isfinite(best_new["cost"]), best_new["code"], code)
        new["code"] = jnp.where(stop, final_code, 0)
        # out of iterations: the best converged position if there is one (a trial was running), else a failure
        out_of_time = (new["code"] == 0) & (it >= max_iter)
        have_best = jnp.isfinite(best_new["cost"]) & (best_new["code"] < 4)
        for k in ("u", "cost", "J", "r"):
            new[k] = jnp.where(out_of_time & have_best, best_new[k], new[k])
        new["code"] = jnp.where(out_of_time, jnp.where(have_best, best_new["code"], 4), new["code"])
        return new

    def init(u0):
        # the start is evaluated by the loop's first pass (``fresh``), not here: one copy of the
        # forward-mode simulation less in the program (it is the largest part of the fit's compile)
        m, inf = spec.drops * spec.n, jnp.asarray(jnp.inf)
        J0, r0 = jnp.zeros((m, spec.n_u), u0.dtype), jnp.zeros(m, u0.dtype)
        zero_i, false = jnp.asarray(0), jnp.asarray(False)
        best0 = dict(u=u0, cost=inf, J=J0, r=r0, code=jnp.asarray(4))
        st = dict(u=u0, cost=inf, J=J0, r=r0, lam=jnp.asarray(1e-3), it=zero_i, code=zero_i, nu=jnp.asarray(2.0),
                  locked=false, trial=false, rejected_side=jnp.zeros(Dt), across_rejected=false, cursor=zero_i, direction=jnp.asarray(0.0),
                  pending=false, fresh=jnp.asarray(True), u_next=u0, best=best0, trial_behind=zero_i)
        if first_order:
            st.update(fo_left=jnp.asarray(spec.first_order_steps), fo_state=spec.first_order.init(u0 / scale), c0=inf)
        return st

    def predicted_minimum(st):
        """The cost at the Gauss-Newton optimum of the chain's local linear model."""
        return gn_optimum(st["u"], st["locked"], st["J"], st["r"], st["cost"])

    def body(st):
        """One iteration of one chain."""
        step_to = propose(st)
        return finish(st, step_to, jax.tree.map(lambda x: x[0], evaluate_many(step_to["u_eval"][None])))

    return _Chain(init, body, propose, finish, evaluate_many, predicted_minimum, m_valid)


class _Chain(NamedTuple):
    """A Levenberg-Marquardt chain's functions (:func:`_lm_chain`). ``body(st)`` is ``finish(st, s,
    evaluate_many(s["u_eval"][None]))`` with ``s = propose(st)``: the loop of several chains vmaps propose and
    finish over them and evaluates all their points in one call of evaluate_many."""

    init: Callable
    body: Callable
    propose: Callable
    finish: Callable
    evaluate_many: Callable
    predicted_minimum: Callable
    m_valid: jax.Array


#: Chain code of a chain stopped because another chain converged lower than it could reach.
DROPPED = 7

#: A chain in its first descent is dropped only after this many iterations in a row in which another chain had
#: converged below the optimum of its local Gauss-Newton model (:func:`_levenberg_marquardt`).
DROP_PATIENCE = 10


def _levenberg_marquardt(spec: Spec, u_starts, obs, soil, device, lo, hi):
    """Levenberg-Marquardt chains from the rows of ``u_starts``, stepped together in one loop.

    A chain still in its first descent is dropped (code ``DROPPED``) once another chain has converged to a
    cost below the optimum of its own local Gauss-Newton model for ``DROP_PATIENCE`` iterations in a row: it
    is unlikely to win, and a vmapped loop would otherwise run every batch entry for as long as its slowest
    chain. Not at once: that model is no bound on what the chain reaches. On a 2 kHz acceleration record
    through 4-150 Hz of order 4 a chain whose model promised no less than the 1.94 of another (wrong) chain
    went on from 3.05 to the minimum, 0.20, in 7 iterations; dropped at once, it left the fit 14-23 % off
    with K_p at its bound (docs/fit.md). Returns the stacked final states.
    """
    chain = _lm_chain(spec, obs, soil, device, lo, hi)
    init, predicted_minimum, m_valid = chain.init, chain.predicted_minimum, chain.m_valid
    converged_codes = jnp.asarray(_CONVERGED_CODES)

    def behind(st):
        """Chains in their first descent whose local model cannot reach the best converged cost."""
        conv = jnp.isin(st["code"], converged_codes)
        best = jnp.min(jnp.where(conv, st["cost"], jnp.inf))
        first = (st["code"] == 0) & ~st["trial"] & ~jnp.isfinite(st["best"]["cost"]) & ~st["fresh"]
        return first & (jax.vmap(predicted_minimum)(st) > best)

    def active(st):
        dropped = st["behind"] >= DROP_PATIENCE
        return (st["code"] == 0) & ~dropped, dropped

    def body(st):
        run, _ = active(st)
        step_to = jax.vmap(chain.propose)(st)
        new = jax.vmap(chain.finish)(st, step_to, chain.evaluate_many(step_to["u_eval"]))
        new = jax.tree.map(lambda a, b: jnp.where(run.reshape(run.shape + (1,) * (a.ndim - 1)), a, b), new, st)
        new["behind"] = jnp.where(run & behind(new), new["behind"] + 1, jnp.where(run, 0, new["behind"]))
        return new

    st0 = jax.vmap(init)(u_starts)
    st0["behind"] = jnp.zeros(u_starts.shape[0], jnp.int32)
    st = jax.lax.while_loop(lambda s: jnp.any(active(s)[0]), body, st0)
    code = jnp.where(active(st)[1], DROPPED, st["code"])
    return dict(u=st["u"], cost=st["cost"], J=st["J"], r=st["r"], iterations=st["it"], code=code,
                m=jnp.broadcast_to(m_valid, code.shape))


def _halton(n: int, d: int) -> np.ndarray:
    """First n points of the d-dimensional Halton sequence in (0, 1) (deterministic design)."""
    primes = [2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47][:d]
    out = np.empty((n, d))
    for j, b in enumerate(primes):
        for i in range(n):
            f, r, k = 1.0, 0.0, i + 1
            while k > 0:
                f /= b
                r += f * (k % b)
                k //= b
            out[i, j] = r
    return out


#: Least number of simulations per pass of :func:`_fit_core`'s loop (a pass also holds the 2 P + 1 edge rows).
PASS_ROWS = 8


@partial(jax.jit, static_argnames=("spec",))
def _fit_core(spec: Spec, obs, soil, device, theta_starts, t_imp0, lo, hi):
    """The whole fit of one record (jit; vmap over records for batches). See the module docstring.

    The forward simulations of the global design and of the edge costs (after the local stage) are one and
    the same program: a ``lax.scan`` over passes of R rows simulates the design R starts at a time, runs the
    local stage in a ``lax.cond`` after the design's last pass, and simulates the edge rows in its final
    pass. Two copies of the simulation in the program instead of three (the design's, the edges' and the
    Levenberg-Marquardt's forward-mode one): the simulations are most of the fit's trace and compile time.
    The pass index is not batched, so under ``vmap`` the ``cond`` stays a branch.
    """
    D, P, Dt, n_u = spec.drops, spec.n_theta, spec.n_time, spec.n_u
    N = theta_starts.shape[0]
    R = max(2 * P + 1, PASS_ROWS)
    n_design = -(-N // R)  # passes of the design; one more simulates the edge rows
    pad = n_design * R - N
    design = jnp.concatenate([theta_starts, jnp.broadcast_to(theta_starts[:1], (pad, P))]).reshape(n_design, R, P)
    times0 = t_imp0[:Dt]
    shift_list = spec.time_shifts()  # whole intervals by which the design moves the impact times
    shifts, zero = jnp.asarray(shift_list), int(np.flatnonzero(shift_list == 0)[0])  # zero: the first guess
    basis = jnp.asarray(spec.linear_basis())  # the offset and the filter's start state

    def simulate(theta, t_imp):
        return _predict_drops(spec, theta, t_imp, soil, device, obs["chan"], obs["force"], obs["load"])

    def drop_costs(pred, sw):
        """Cost per drop (D,) with the linear unknowns profiled out, and those unknowns (D, 1 + n_free)."""
        data, mask = obs["data"], obs["mask"]
        w = mask.astype(pred.dtype) * sw
        # the linear unknowns of each drop (offset, the filter's start state) by weighted least squares
        A = basis[None, :, :] * w[:, None, :]  # (D, 1 + n_free, n)
        G = A @ jnp.swapaxes(A, 1, 2)
        G = G + 1e-12 * jnp.eye(basis.shape[0]) * jnp.maximum(jnp.trace(G, axis1=1, axis2=2), 1e-300)[:, None, None]
        lin = jnp.linalg.solve(G, (A @ (w * (data - pred))[:, :, None]))[..., 0]  # (D, 1 + n_free)
        r = w * (pred + lin @ basis - data)
        c = 0.5 * jnp.sum(r * r, axis=1)
        return jnp.where(jnp.isfinite(c), c, jnp.inf), lin

    def profiled_cost(pred, sw, t_row):
        """A design row's cost with each drop's impact time at the best of its shifts by whole intervals: the
        simulated channel and weights moved by m samples are those of the impact time moved by m T (the same
        sub-sample phase; the filter is linear and starts at rest), so no further simulation is needed.
        Returns (cost, linear unknowns, impact times) at the best shifts, then (cost, linear unknowns) at the
        first guess."""
        def at(m):
            k = jnp.arange(spec.n) - m
            inside = (k >= 0)[None, :]
            moved = jnp.clip(k, 0, spec.n - 1)  # beyond the end: hold the last value (at rest)
            c, lin = drop_costs(jnp.where(inside, pred[:, moved], 0.0), jnp.where(inside, sw[:, moved], 1.0))
            t = t_row + m * spec.T
            ok = (t >= lo[P:P + Dt]) & (t <= hi[P:P + Dt])
            return c.at[:Dt].set(jnp.where(ok, c[:Dt], jnp.inf)), lin

        c, lin = jax.vmap(at)(shifts)  # (S, D), (S, D, 1 + n_free)
        pick = jnp.argmin(c, axis=0)  # per drop: the drops' costs are separate given the parameters
        flat = lambda total, lin: (jnp.where(jnp.isfinite(total), total, jnp.inf),  # noqa: E731
                                   jnp.concatenate([lin[:, 0], lin[:, 1:].ravel()]))
        best = flat(jnp.sum(jnp.take_along_axis(c, pick[None], axis=0)[0]),
                    jnp.take_along_axis(lin, pick[None, :, None], axis=0)[0])
        # a chain starts at the centre of the interval that its shift was evaluated in (k0 + m, k0 as in
        # _predict_drops): t_row + m T itself lies on a sample time where t_row does, and rounding can then
        # put it into the interval before (a fit at 5 kHz stopped one interval early, E_dyn_l 16 % low)
        t_best = (jnp.floor(t_row / spec.T) + 0.5 + shifts[pick[:Dt]]) * spec.T
        return best + (t_best,) + flat(jnp.sum(c[zero]), lin[zero])

    def local_stage(costs, lins, times, costs_g, lins_g):
        """The Levenberg-Marquardt chains from the best starts; the best chain and the edge rows. ``refine``
        chains start from the best candidates at the first guess of the impact times (``costs_g``,
        ``lins_g``), ``refine`` more from the best at their best shifts of it: where the acceleration jumps
        at the impact the guess lies intervals early, and on band-limited records a shift chosen at a
        candidate's parameters can lead into a worse basin (K_p 59 % high); the least cost wins."""
        def starts(costs, lins, times):
            costs, lins = costs.reshape(-1)[:N], lins.reshape(n_design * R, -1)[:N]
            order = jnp.argsort(costs)[: spec.refine]
            return jnp.concatenate([theta_starts[order], times[order], lins[order]], axis=1)

        u_starts = jnp.clip(jnp.concatenate([starts(costs_g, lins_g, jnp.broadcast_to(times0, (N, Dt))),
                                             starts(costs, lins, times.reshape(n_design * R, Dt)[:N])]), lo, hi)
        chains = _levenberg_marquardt(spec, u_starts, obs, soil, device, lo, hi)
        converged = jnp.isin(chains["code"], jnp.asarray(_CONVERGED_CODES))
        key = jnp.where(converged, chains["cost"], jnp.inf)
        best = jnp.where(jnp.any(converged), jnp.argmin(key), jnp.argmin(chains["cost"]))
        pick = jax.tree.map(lambda x: x[best], chains)
        pick["chain_costs"] = chains["cost"]
        pick["chain_codes"] = chains["code"]
        pick["chain_u"] = chains["u"]
        # the edge rows: each parameter at the low and the high bound of its range with the other unknowns at
        # the best position, then the best position itself (its unweighted residual is reported)
        idx = jnp.concatenate([jnp.arange(P), jnp.arange(P), jnp.full(R - 2 * P, -1)])
        vals = jnp.concatenate([lo[:P], hi[:P], jnp.zeros(R - 2 * P)])  # the last rows keep every unknown
        others = 1.0 - jax.nn.one_hot(idx, n_u, dtype=pick["u"].dtype)  # (R, n_u); idx -1: none
        return pick, others, jnp.where(others > 0, pick["u"][None, :], vals[:, None])

    costs0 = jnp.full((n_design, R), jnp.inf, dtype=jnp.float64)
    lins0 = jnp.zeros((n_design, R, D * (1 + spec.n_free)), dtype=jnp.float64)
    times_0 = jnp.zeros((n_design, R, Dt), dtype=jnp.float64)
    # the local stage's outputs as zeros for the loop's start: its shapes from a trace that the cond reuses
    # (an inner jit caches its trace; tracing the local stage twice cost 2 s)
    local_stage = jax.jit(local_stage)
    stage0 = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype),
                          jax.eval_shape(local_stage, costs0, lins0, times_0, costs0, lins0))
    sims0 = (jnp.zeros((R, D, spec.n)), jnp.zeros((R, D, spec.n)))  # a pass's simulated channels and weights

    def one_pass(c, p):
        costs, lins, times, costs_g, lins_g, stage, _ = c
        in_design = p < n_design
        theta = jnp.where(in_design, design[jnp.minimum(p, n_design - 1)], stage[2][:, :P])
        t_rows = jnp.where(in_design, jnp.broadcast_to(times0, (R, Dt)), stage[2][:, P:P + Dt])
        pred, sw = jax.vmap(simulate)(theta, t_rows)
        cost, lin, t_best, cost_g, lin_g = jax.vmap(profiled_cost)(pred, sw, t_rows)
        real = p * R + jnp.arange(R) < N  # the padding rows never count
        cost, cost_g = jnp.where(real, cost, jnp.inf), jnp.where(real, cost_g, jnp.inf)
        this = jnp.arange(n_design) == p
        costs, costs_g = (jnp.where(this[:, None], x[None, :], xs) for x, xs in ((cost, costs), (cost_g, costs_g)))
        lins, lins_g, times = (jnp.where(this[:, None, None], x[None], xs)
                               for x, xs in ((lin, lins), (lin_g, lins_g), (t_best, times)))
        stage = jax.lax.cond(p == n_design - 1, local_stage, lambda *_: stage, costs, lins, times, costs_g, lins_g)
        return (costs, lins, times, costs_g, lins_g, stage, (pred, sw)), None

    (_, _, _, costs, _, (pick, others, u_rows), (pred, sw)), _ = jax.lax.scan(
        one_pass, (costs0, lins0, times_0, costs0, lins0, stage0, sims0), jnp.arange(n_design + 1))
    pick["start_costs"] = costs.reshape(-1)[:N]

    # cost with one parameter at a bound of its range and the other unknowns re-adjusted by one linearised
    # Gauss-Newton step (an approximate profile): where it is within the 95 % threshold of the minimum, the
    # record cannot bound the parameter on that side
    J_b = pick["J"]

    def edge_cost(others_e, u_e, pred_e, sw_e):
        r_plain, sw_flat = _residual_of(spec, u_e, pred_e, sw_e, obs)
        r_e = sw_flat * r_plain
        Jo = J_b * others_e
        H = Jo.T @ Jo + jnp.diag(1.0 - others_e) + 1e-12 * jnp.diag(jnp.diag(Jo.T @ Jo))
        step = -others_e * jnp.linalg.solve(H, Jo.T @ r_e)
        r_c = r_e + Jo @ step  # linearised re-adjustment (no second simulation: one scan less to compile)
        c_e, c_c = 0.5 * jnp.sum(r_e * r_e), 0.5 * jnp.sum(r_c * r_c)
        c = jnp.minimum(jnp.where(jnp.isfinite(c_e), c_e, jnp.inf), jnp.where(jnp.isfinite(c_c), c_c, jnp.inf))
        return c, r_plain

    costs_e, plain = jax.vmap(edge_cost)(others, u_rows, pred, sw)
    pick["edge_costs"] = costs_e[: 2 * P].reshape(2, P)
    pick["r_plain"] = plain[2 * P]
    return pick


# ----------------------------------------------------------------------------------------------------------
# starting values from a record


def _onset(x, fs: float, level: float = 0.1, noise_sd: float = 6.0):
    """(baseline, index of the first sample beyond the threshold, peak index) of a drop segment.

    Threshold: ``level`` x the peak deviation from the baseline (the median of the first 2 ms). Where the
    segment starts quiet (a pre-trigger, not a record that starts inside the pulse: the first 2 ms, at least
    5 samples, mostly within that threshold), at least ``noise_sd`` x the noise sd, so that a noise sample in a long
    pre-trigger is not taken for the impact (at 10 % of the peak a noise sd of 3 % of it triggers within a
    few hundred samples). The sd is the median absolute deviation of the whole quiet part, every sample up
    to 5 ms before the signal first reaches half its peak (at least the first 2 ms): from the first 2 ms
    alone (8 samples at 4 kHz) it came out low often enough that 3 % noise in a 0.3 s pre-trigger was taken
    for the impact in a quarter of the records.

    A pre-trigger shorter than 2 ms (40 samples at 20 kHz hold only 2 ms) would put the pulse into that
    median: the baseline window ends where the signal first leaves the level of its first few samples."""
    x = np.asarray(x, float)
    n_base = max(3, min(len(x) // 10, int(0.002 * fs)))
    head = np.abs(x - np.median(x[: min(n_base, 5)]))
    leave = int(np.flatnonzero(head >= level * head.max())[0]) if head.max() > 0 else n_base
    if leave >= 3:  # a pre-trigger (not a record that starts inside the pulse): the baseline from before the pulse
        n_base = min(n_base, leave)
    base = np.median(x[:n_base])
    dev = np.abs(x - base)
    k_peak = int(np.argmax(dev))
    threshold = level * dev[k_peak]
    # quiet: most of the first samples (at least 5, where the pulse is not within them) below the threshold;
    # a noise sample beyond it is no pulse (at 1.2 kHz the first 2 ms are 3 samples)
    half = int(np.flatnonzero(dev >= 0.5 * dev[k_peak])[0])
    if np.mean(dev[: max(n_base, min(5, half))] < threshold) >= 0.6:
        quiet = x[: max(n_base, half - int(0.005 * fs))]
        sd = 1.4826 * np.median(np.abs(quiet - np.median(quiet)))
        threshold = min(max(threshold, noise_sd * sd), dev[k_peak])
    return base, int(np.flatnonzero(dev >= threshold)[0]), k_peak


#: A load-driven fit's force counts as loaded beyond this many noise sd (driven.cubic_nodes' threshold).
LOADED_SD = 3.0


def _force_onset(F, fs: float, level: float = 0.01, noise_sd: float = 6.0, back_sd: float = LOADED_SD) -> tuple[int, float, float]:
    """Index (>= 1) of the first loaded sample of a load-cell force segment (the impact lies in the interval
    before it), the force at rest (the pre-trigger's median) [N] and the noise sd [N].

    The first sample beyond ``level`` x the peak and ``noise_sd`` x the noise sd of the pre-trigger (the
    median absolute deviation from the median of the samples up to 1 ms before the first crossing of 10 % of
    the peak, and of those from 1 ms after the last); then back over the samples before it that are still beyond ``back_sd`` sd, so that with a
    noisy force (1 % of its peak: 6 sd are 6 %) the first sample after the impact, which holds the jump c v
    (about 5 % of the peak for the standard device), is not skipped."""
    F = np.asarray(F, float)
    rise = np.flatnonzero(F - np.median(F[:3]) >= 0.1 * np.ptp(F))
    rose = rise.size and np.ptp(F) > 0
    head = F[: max(3, (int(rise[0]) if rose else len(F)) - int(0.001 * fs))]
    # the noise from the pre-trigger and from the samples 1 ms after the last beyond 10 %: a short pre-trigger
    # alone (5 samples at 2 kHz) gave sd a third of the noise's, and the step back then took noise samples
    tail = F[int(rise[-1]) + int(0.001 * fs) + 1:] if rose else F[:0]
    base = np.median(head)
    dev = F - base
    quiet = np.concatenate([head - base, tail - np.median(tail)]) if tail.size else head - base
    sd = 1.4826 * np.median(np.abs(quiet))
    above = np.flatnonzero(dev >= max(level * np.max(dev), noise_sd * sd))
    k = int(above[0]) if above.size else 1
    while k > 1 and dev[k - 1] > back_sd * sd:
        k -= 1
    return max(k, 1), float(base), float(sd)


def _quadratic_onset(x, fs: float, low: float = 0.1, high: float = 0.4) -> float:
    """Estimated impact time [s from the segment's first sample] of a displacement record: near the impact
    the settlement grows like (t - t_imp)^2, so sqrt(deviation) is linear in t; the line through the
    (interpolated) crossings of ``low`` and ``high`` x the peak deviation meets 0 at the impact."""
    base, k1, kp = _onset(x, fs, level=low)
    dev = np.abs(np.asarray(x, float) - base)
    peak = dev[kp]

    def crossing(level):
        k = int(np.flatnonzero(dev[: kp + 1] >= level * peak)[0])
        if k == 0:
            return 0.0
        lo, hi = dev[k - 1], dev[k]
        return (k - 1 + (level * peak - lo) / max(hi - lo, 1e-300)) / fs

    t_a, t_b = crossing(low), crossing(high)
    ra, rb = math.sqrt(low), math.sqrt(high)
    return t_a - (t_b - t_a) * ra / (rb - ra)


#: The soil fields a start estimated from the record sets (:func:`_record_start_soil`): moduli, stiffnesses
#: and the lumped damping.
_START_FIELDS = ("E_dyn", "E_dyn_l", "E_dyn_u", "K_p", "K", "C")


def _values_text(soil) -> str:
    return ", ".join(f"{k} = {float(getattr(soil, k)):.3g}" for k in type(soil)._data_fields if k in _START_FIELDS)


def _resolvable_start(soil, device, options, tries: int = 40):
    """A start estimated from the record, its moduli, stiffnesses and damping halved until the fit's step
    resolves it (:func:`lfwd_jax.solver.resolution_check`). A start is only where the multi-start design is
    centred; a record with two samples before the impact gave one 35 times too stiff (the baseline inside
    the pulse), which the step check then rejected with an error about a dt the user never set."""
    for _ in range(tries):
        _, error = resolution_check(assemble(device, soil.coefficients(device.plate_radius)), options)
        if error is None:
            break
        soil = _with_values(soil, {k: 0.5 * float(getattr(soil, k)) for k in type(soil)._data_fields
                                   if k in _START_FIELDS})
    return soil


def _record_start_soil(soil, device, x, fs, series):
    """Starting moduli estimated from the record when the scenario does not give them (see fit())."""
    if series != "ap":
        return soil
    base, k1, _ = _onset(x, fs)
    a = np.asarray(x[k1:], float) - base
    v = np.cumsum(a) / fs
    z = np.cumsum(v) / fs
    s_est = max(float(np.max(z[: int(0.03 * fs)])), 1e-5)
    force = EVD_STRESS * math.pi * float(device.plate_radius) ** 2  # the standard's reference load on the plate
    K_eff = force / s_est  # over the estimated settlement
    nu = float(getattr(soil, "poisson", 0.3))
    E = K_eff / cone_stiffness(1.0, nu, float(device.plate_radius))
    # lumped soil: K over the settlement too, and C at a damping ratio of 1/2 on the plate's mass (eq 9)
    M = float(device.plate_mass) + float(device.guide_rod_mass) + float(getattr(soil, "dM", 0.0))
    guess = {"E_dyn": E, "E_dyn_l": E, "E_dyn_u": 2 * E, "K_p": 2 * K_eff, "K": K_eff, "C": math.sqrt(K_eff * M)}
    return _with_values(soil, {k: float(v) for k, v in guess.items() if k in type(soil)._data_fields})


# ----------------------------------------------------------------------------------------------------------
# what users call


@dataclasses.dataclass(frozen=True)
class FitResult(JsonOutput):
    """The outcome of :func:`fit`: estimates, intervals, correlation, quality and diagnostics.

    ``parameters``/``ci95``/``std`` map names to values in SI units. ``converged`` false means the fit
    failed: its numbers must not be used (``message`` says why). ``warnings`` lists identifiability and
    quality problems. ``time``, ``measured``, ``fitted`` (drops, n) hold the compared signals.
    """

    record: str
    channel: str
    parameters: dict
    ci95: dict
    std: dict
    correlation: dict
    rms_residual: float
    r_squared: float
    impact_time_s: list
    impact_time_ci95: list
    offset: list
    offset_std: list
    converged: bool
    iterations: int
    message: str
    warnings: list
    n_samples: int
    noise_std: float
    soil: object = None
    device: object = None
    time: np.ndarray = None
    measured: np.ndarray = None
    fitted: np.ndarray = None
    mask: np.ndarray = None
    chains: dict = None
    band: tuple | None = None
    band_order: int = 2  # the modelled band limit's Butterworth order (of each part), where band is not None
    force: np.ndarray = None  # the driving force (drops, n) of a load-driven fit (from rest), else None
    load_threshold: np.ndarray = None  # (drops,) [N]: above it that force counts as loaded (driven.cubic_nodes)
    #: the residuals' noise model behind the intervals: ar_order (0: independent) and lag1 autocorrelation of
    #: the residuals, chain_fraction (the band-limited share of the variance, None where the chain's model is
    #: not used) and chain_integrated (that noise integrated after the filter: a device's velocity), dof (of
    #: the t intervals) and interval_factor, the largest factor by which it widened a parameter's interval over
    #: the independent-noise one (docs/fit.md, Uncertainty)
    residual_noise: dict = None
    #: the fit's simulation step [s] (the record's interval over its substeps), whether it was refined below
    #: the default dt_max because the start or the estimate needed finer steps (see :func:`fit`, dt_max), and
    #: why ("" where it was not): "stiff near field" or "stiff soil" (:func:`_refit_step`)
    step_s: float = None
    step_refined: bool = False
    step_reason: str = ""
    #: what :attr:`evaluation` is computed from (fit_evaluation's arguments), None for a failed fit
    evaluation_inputs: tuple = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def evaluation(self) -> dict | None:
        """The standard test's figures of the fitted model (:func:`fit_evaluation`): s_max_mm, Evd_MN_m2 and
        s_over_v_ms of one drop from rest on the fitted soil and device, and ``ci95`` {figure: [low, high]}
        from the parameters' covariance (delta method); None for a failed fit. Computed on first use (its
        program's first compile takes a few seconds) and kept."""
        if self.evaluation_inputs is None:
            return None
        kept = self.__dict__.get("_evaluation")
        if kept is None:
            kept = (fit_evaluation(*self.evaluation_inputs),)
            object.__setattr__(self, "_evaluation", kept)
        return kept[0]

    @property
    def unit(self) -> str:
        return split_unit(self.channel)[2]

    def summary_dict(self) -> dict:
        """The JSON document (keys in RESULT_KEYS plus details); only finite numbers, None otherwise."""
        f = json_number
        rms_key = f"rms_residual_{split_unit(self.channel)[1]}"
        d = {
            "record": self.record,
            "channel": self.channel,
            "parameters": {k: f(v) for k, v in self.parameters.items()},
            "ci95": {k: [f(a), f(b)] for k, (a, b) in self.ci95.items()},
            "std": {k: f(v) for k, v in self.std.items()},
            "correlation": {k: {kk: f(vv) for kk, vv in row.items()} for k, row in self.correlation.items()},
            rms_key: f(self.rms_residual),
            "r_squared": f(self.r_squared),
            "impact_time_s": f(self.impact_time_s[0]) if len(self.impact_time_s) == 1 else [f(t) for t in self.impact_time_s],
            "impact_time_ci95": [[f(a), f(b)] for a, b in self.impact_time_ci95],
            "offset": [f(o) for o in self.offset],
            "offset_std": [f(o) for o in self.offset_std],
            "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "message": self.message,
            "warnings": list(self.warnings),
            "n_samples": int(self.n_samples),
            "noise_std": f(self.noise_std),
            "residual_noise": dict(self.residual_noise) if self.residual_noise else None,
            "soil_model": getattr(self.soil, "name", None),
            "band_limit_hz": list(self.band) if self.band else None,
            "band_order": int(self.band_order) if self.band else None,
            "step_s": json_number(self.step_s) if self.step_s is not None else None,
            "step_refined": bool(self.step_refined),
            "step_reason": self.step_reason,
            "evaluation": _finite_tree(self.evaluation),
        }
        if rms_key != "rms_residual_m_s2":
            d["rms_residual_m_s2"] = None  # the key tools rely on; this channel is not an acceleration
        return d

    def summary(self) -> str:
        """A readable table of the estimates with their intervals, and the fit's quality and warnings."""
        lines = [f"Fit of {self.record} ({self.channel}, {self.n_samples} samples, model {getattr(self.soil, 'name', '?')})"]
        status = "converged" if self.converged else "FAILED"
        lines.append(f"  {status} after {self.iterations} iterations: {self.message}")
        lines.append(f"  {'parameter':<30}{'estimate':>13}{'95% interval':>30}{'rel. sd':>10}")
        for k, v in self.parameters.items():
            lo, hi = self.ci95[k]
            rel = self.std[k] / abs(v) if v else float("nan")
            unit, f = display_unit(k)
            label = f"{k} [{unit}]" if unit else k
            lines.append(f"  {label:<30}{v * f:>13.5g}   [{lo * f:>11.5g}, {hi * f:>11.5g}]{rel:>10.2%}")
        for i, (t, (a, b)) in enumerate(zip(self.impact_time_s, self.impact_time_ci95)):
            label = "impact time" + (f" {i + 1}" if len(self.impact_time_s) > 1 else "")
            lines.append(f"  {label:<14}{t * 1e3:>10.4f} ms   [{a * 1e3:>8.4f}, {b * 1e3:>8.4f}] ms")
        lines.append(f"  RMS residual {self.rms_residual:.4g} {self.unit}, R^2 = {self.r_squared:.6f}")
        ev = self.evaluation
        if ev:
            lines.append("  fitted model, one drop from rest: " + ", ".join(
                f"{label} = {ev[k]:.4g} [{ev['ci95'][k][0]:.4g}, {ev['ci95'][k][1]:.4g}] {unit}"
                for k, label, unit in (("s_max_mm", "s_max", "mm"), ("Evd_MN_m2", "Evd", "MN/m²"),
                                       ("s_over_v_ms", "s/v", "ms"))))
        if self.step_refined:
            lines.append(f"  simulated with steps of {self.step_s:.3g} s, finer than the default {DT_MAX:g} s: "
                         f"{_REASON_TEXT.get(self.step_reason, self.step_reason)}")
        rn = self.residual_noise or {}
        if rn.get("interval_factor", 1.0) > 1.0:
            if rn.get("chain_fraction") is not None:
                path = "the band limit and the device's integration" if rn.get("chain_integrated") else "the band limit"
                what = f"noise through {path}, {rn['chain_fraction']:.0%} of its variance"
            else:
                what = f"residuals correlated, AR({rn['ar_order']}), lag-1 autocorrelation {rn['lag1']:+.2f}"
            lines.append(f"  {what}: sd up to {rn['interval_factor']:.2g} x that for independent noise, "
                         f"intervals of Student's t with {rn['dof']:.3g} degrees of freedom")
        names = list(self.parameters)
        if len(names) > 1:
            lines.append("  correlation: " + ", ".join(
                f"{a}/{b} {self.correlation[a][b]:+.2f}" for i, a in enumerate(names) for b in names[i + 1:]))
        for w in self.warnings:
            lines.append(f"  warning: {w}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    def __repr__(self) -> str:  # notebooks show the summary, not every array
        return self.summary()

    def plot(self, path=None):
        """Measured against fitted signal, residuals, plate displacement and the soil's force-displacement loop."""
        from .plotting import plot_fit

        return plot_fit(self, path)

    def simulate(self, **overrides):
        """Simulate the fitted soil and device (a :class:`~lfwd_jax.result.Result`)."""
        from .api import simulate

        return simulate(self.soil, self.device, **overrides)


#: Units of the fittable fields (SI, as in the JSON) and the scale the printed summary uses.
PARAMETER_UNITS = {
    "E_dyn": ("MPa", 1e-6), "E_dyn_l": ("MPa", 1e-6), "E_dyn_u": ("MPa", 1e-6), "K_p": ("MN/m", 1e-6),
    "K": ("MN/m", 1e-6), "C": ("kN s/m", 1e-3), "dM": ("kg", 1.0), "poisson": ("", 1.0), "density": ("kg/m³", 1.0),
    "drop_mass": ("kg", 1.0), "guide_rod_mass": ("kg", 1.0), "plate_mass": ("kg", 1.0), "plate_radius": ("m", 1.0),
    "drop_height": ("m", 1.0), "buffer_stiffness": ("kN/m", 1e-3), "buffer_damping": ("N s/m", 1.0),
    "buffer_precompression": ("mm", 1e3),
}


def display_unit(name: str) -> tuple:
    """(unit, factor from SI) in which the summary prints the parameter ``name`` (``device.`` prefix allowed)."""
    return PARAMETER_UNITS.get(name.split(".", 1)[-1], ("", 1.0))


def _finite_tree(tree):
    """``tree`` (dicts and lists of numbers) with every number a float and every non-finite one None."""
    if isinstance(tree, dict):
        return {k: _finite_tree(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_finite_tree(v) for v in tree]
    return None if tree is None else json_number(tree)


def _resolve_band(band_limit, record: Record):
    if band_limit is None or band_limit is False:
        return None
    if band_limit == "record":
        return record.band_limit
    if band_limit is True:
        return record.band_limit or (8.0, 100.0)
    lo, hi = band_corners(band_limit, "band_limit", "of a fit")  # a BandLimit's order: prepare's band_order
    if not (0 < lo < hi < 0.5 / record.dt):
        raise ParameterError("band_limit", f"must satisfy 0 < low < high < fs/2 = {0.5 / record.dt:g} Hz, got {lo:g}, {hi:g}")
    return (lo, hi)


def _resolve_band_order(band_order, band_limit, band, record: Record) -> int:
    """The modelled filter's Butterworth order: band_order if given (checked by :func:`_settings`), else a
    BandLimit's own order, else the record's ``band_order`` metadata (also under corners given as a pair: the
    line describes the device's filter), else 2. Without a band limit: 2 (unused)."""
    if band_order is not None:
        return int(band_order) if band is not None else 2
    if isinstance(band_limit, BandLimit):
        return band_limit.order
    if band is None and not isinstance(band_limit, str):
        return 2  # not filtered: the record's metadata is not read
    return record.band_order or 2  # (a malformed line, or one without band_limit_hz, is an error)


def _segments(record: Record, column: str, drop, joint: bool, window: float | None):
    x = record.channel(column)
    fs = record.fs
    ranges = detect_drops(x, fs, cumulative=CHANNELS[column] == "zp")  # a displacement keeps each permanent set
    if not ranges:
        raise RecordError(f"record {record.name}", f"column {column} holds no impact (the signal is constant)")
    if joint:
        chosen = list(range(len(ranges)))
    elif drop is None:
        chosen = [0]  # the first drop unless told otherwise
    else:
        if not isinstance(drop, int) or not 0 <= drop < len(ranges):
            raise ParameterError("drop", f"must be an integer in [0, {len(ranges) - 1}] (the record holds {len(ranges)} drop(s)), got {drop!r}")
        chosen = [drop]
    segs = []
    for i in chosen:
        a, b = ranges[i]
        seg = x[a:b]
        base, k1, kp = _onset(seg, fs)
        if kp >= len(seg) - int(0.005 * fs):
            raise RecordError(f"record {record.name}", f"drop {i} is cut off: its peak lies within 5 ms of the segment's end")
        start = a if window is None else max(a, a + k1 - int(round(PRE_WINDOW_S * fs)))
        stop = b if window is None else min(b, a + k1 + int(round(window * fs)))
        k1 -= start - a
        if (stop - start) / fs < 0.01:
            raise RecordError(f"record {record.name}", f"drop {i} is too short to fit: {(stop - start) / fs * 1e3:.1f} ms after its start")
        segs.append((i, start, stop, k1))
    return segs


@dataclasses.dataclass(frozen=True)
class Prepared:
    """A record made ready for the fit core: padded data, mask, starts and bounds (one batch entry)."""

    record: Record
    channel: str
    spec: "Spec"
    data: np.ndarray
    mask: np.ndarray
    design: np.ndarray
    t_imp0: np.ndarray
    t_start: list
    lo: np.ndarray
    hi: np.ndarray
    soil: object
    device: object
    band: tuple | None
    tol: tuple = (1e-6, 1e-5, 1e-6, 200)  # ftol, xtol, gtol, max_iter (traced: no recompilation)
    force: np.ndarray = None  # (drops, n) driving force of the load-driven mode (zeros otherwise)
    load: np.ndarray = None  # (drops,) the level [N] above which that force counts as loaded (zeros otherwise)
    auto_step: bool = False  # dt_max was not given: a stiff near field in the estimate is fitted again finer
    step_reason: str = ""  # "stiff soil" where dt_max was not given and the start needed a finer step than DT_MAX


def _settings(starts, refine, max_iter, window, dt_max, band_limit="record", band_order=None):
    """The fit's settings that do not depend on a record (checked once by fit_many, not per record)."""
    for name, val, lo, hi in (("starts", starts, 1, 4096), ("refine", refine, 1, 64), ("max_iter", max_iter, 1, 10000)):
        if isinstance(val, bool) or not isinstance(val, int) or not lo <= val <= hi:
            raise ParameterError(name, f"must be an integer in [{lo}, {hi}], got {val!r}")
    # at most 5 s: the fit simulates the window and its margins, within a simulation's 10 s (an impact lasts
    # about 20 ms)
    if window is not None and not (isinstance(window, (int, float)) and 0.01 <= window <= 5.0):
        raise ParameterError("window", f"must be in [0.01, 5] s, got {window!r}")
    if dt_max is not None and not (isinstance(dt_max, (int, float)) and 1e-6 <= dt_max <= 1e-3):
        raise ParameterError("dt_max", f"must be in [1e-6, 1e-3] s, got {dt_max!r}")
    if band_order is not None:
        if isinstance(band_order, bool) or not isinstance(band_order, (int, np.integer)) or not 1 <= band_order <= 8:
            raise ParameterError("band_order", f"must be an integer in [1, 8], got {band_order!r}")
        if isinstance(band_limit, BandLimit) and band_limit.order != band_order:
            raise ParameterError("band_order", f"is {band_order}, but the BandLimit given as band_limit has order "
                                 f"{band_limit.order}: give one of them")


#: Keys of a scenario's [fit] section (defaults of :func:`fit`, :func:`fit_many` and
#: ``lfwd fit``; keyword arguments and command-line options override them): key -> (type, help).
FIT_SECTION = {
    "parameters": ("list of names", "parameters to fit, as --fit (or one comma-separated string)"),
    "channel": ("string", "record column, as --channel"),
    "drop": ("integer >= 0", "drop of a multi-drop record, as --drop"),
    "joint": ("boolean (true or false)", "fit all drops together, as --joint"),
    "band_limit": ("[low, high] pair in Hz, or false", "as --band-limit / --no-band-limit"),
    "band_order": ("integer in [1, 8]", "Butterworth order of each part of the band limit, as --band-order"),
    "window": ("number in [0.01, 5] s", "as --window"),
    "starts": ("integer in [1, 4096]", "as --starts"),
    "dt_max": ("number in [1e-6, 1e-3] s", "largest simulation step of the fit (default 1e-4 s; finer where the fitted near field or soil is stiff)"),
}


def fit_section(scenario) -> dict:
    """The fit options of the scenario's [fit] section, checked (one-line errors naming fit.<key>)."""
    from .scenario import Scenario

    section = scenario.extra.get("fit", {}) if isinstance(scenario, Scenario) else {}
    if not isinstance(section, dict):
        raise ParameterError("fit", "must be a table of fit options")
    kw = {}
    for key, value in section.items():
        if key not in FIT_SECTION:
            raise ParameterError(f"fit.{key}", f"unknown key; allowed: {', '.join(FIT_SECTION)}")
        kind = FIT_SECTION[key][0]
        bad = ParameterError(f"fit.{key}", f"must be {'an' if kind[0] in 'aeiou' else 'a'} {kind}, got {value!r}")
        if key == "parameters":
            if isinstance(value, str):
                value = [v.strip() for v in value.split(",") if v.strip()]
            if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
                raise bad
            value = ",".join(value)
        elif key == "channel" and not isinstance(value, str):
            raise bad
        elif key == "joint" and not isinstance(value, bool):
            raise bad
        elif key == "band_order":  # its range: _settings (the error then names fit.band_order too)
            if isinstance(value, bool) or not isinstance(value, int):
                raise bad
        elif key in ("drop", "starts"):
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if key == "drop" else 1):
                raise bad
        elif key in ("window", "dt_max"):  # their ranges: _settings (the error then names fit.<key> too)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise bad
            value = float(value)
        elif key == "band_limit":
            if value is False:
                value = None
            elif (isinstance(value, list) and len(value) == 2
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
                value = tuple(float(v) for v in value)
            else:
                raise bad
        kw[key] = value
    return kw


def fit_options(scenario, kwargs: dict, caller: str = "fit") -> tuple:
    """The keyword arguments of a fit: those given, over the scenario's [fit] section (then prepare's
    defaults); and the keys that came from the section (for :func:`_named`). An unknown keyword is a
    TypeError that names ``caller`` and the allowed keywords."""
    allowed = tuple(inspect.signature(prepare).parameters)[2:]
    for key in kwargs:
        if key not in allowed:
            raise TypeError(f"{caller}() got an unexpected keyword argument {key!r}; allowed: {', '.join(allowed)}")
    section = fit_section(scenario)
    return {**section, **kwargs}, frozenset(section) - frozenset(kwargs)


#: How the fit's keyword arguments are named in errors: by default the keyword itself (``parameters``,
#: ``window``); ``lfwd fit`` sets its options here (:func:`option_names`). A key that came from the
#: scenario's [fit] section is always named ``fit.<key>``.
_OPTION_NAMES = contextvars.ContextVar("lfwd_fit_option_names", default={})


@contextlib.contextmanager
def option_names(names: dict):
    """Within the block, errors about a fit keyword ``key`` name ``names[key]`` instead (the command line's
    ``--fit`` for ``parameters``)."""
    token = _OPTION_NAMES.set(dict(names))
    try:
        yield
    finally:
        _OPTION_NAMES.reset(token)


def _named(err: ParameterError, from_section) -> ParameterError:
    """``err`` with its field named as the user gave the value: ``fit.<key>`` where the scenario's [fit]
    section gave it, the command-line option under ``lfwd fit``, else the keyword argument."""
    key, dot, rest = err.field.partition(".")
    if key not in inspect.signature(prepare).parameters or key in ("soil", "device") and dot:
        return err  # not a keyword of the fit, or a model's own field (soil.K_p)
    if key in from_section:
        field = f"fit.{err.field}"
    else:
        field = _OPTION_NAMES.get().get(key, key) + dot + rest
    return err if field == err.field else type(err)(field, err.message)


def _model_setup(scenario, soil, device):
    from .scenario import Scenario

    if isinstance(scenario, Scenario):
        soil = scenario.soil if soil is None else soil
        device = scenario.device if device is None else device
    elif scenario is not None:
        raise ParameterError("scenario", f"must be a lfwd_jax.Scenario (lf.load(...)), got {type(scenario).__name__}")
    device = Device() if device is None else device
    if soil is None:
        raise ParameterError("soil", "give a scenario or a soil model (object or name)")
    from_record = isinstance(soil, str)
    if from_record:
        if soil not in DEFAULT_FIT:
            raise ParameterError("soil", f"must be one of {', '.join(DEFAULT_FIT)} to be fitted, got {soil!r}")
        cls = SOIL_MODELS[soil]
        soil = cls(**{k: 1e8 for k in cls._data_fields if k not in ("poisson", "density", "dM")})
    if getattr(soil, "name", None) not in DEFAULT_FIT:
        raise ParameterError("soil.model", f"{getattr(soil, 'name', soil)!r} has no parameters to fit; use one of {', '.join(DEFAULT_FIT)}")
    return soil, device, from_record


def prepare(record, scenario=None, *, soil=None, device=None, parameters=None, channel: str | None = None,
            drop: int | None = None, joint: bool = False, band_limit="record", band_order: int | None = None,
            window: float | None = 0.04, dt_max: float | None = None, starts: int = 24, refine: int = 2,
            max_iter: int = 200, ftol: float = 1e-6, xtol: float = 1e-5, gtol: float = 1e-6, bounds: dict | None = None,
            first_order=None, first_order_steps: int = 0, driven: bool = False) -> Prepared:
    """Read and validate one record and set up its fit (see :func:`fit` for the arguments)."""
    _settings(starts, refine, max_iter, window, dt_max, band_limit, band_order)
    auto_step = dt_max is None
    dt_max = DT_MAX if auto_step else dt_max
    soil, device, from_record = _model_setup(scenario, soil, device)
    rec = record if isinstance(record, Record) else read_record(record, require=None)
    if channel is None:
        motion = [c for c in CHANNELS if c in rec.channels and not (driven and c == DRIVING_CHANNEL)]
        if not motion:
            raise RecordError(f"record {rec.name}", f"has no motion channel to fit (columns: {', '.join(rec.channels)})")
        channel = motion[0]
    channel = si_column(channel)  # the file's name in other units (plate_acceleration_g) names its SI column
    if channel not in CHANNELS:
        raise ParameterError("channel", f"must be one of {', '.join(CHANNELS)}, got {channel!r}")
    if driven:
        if channel == DRIVING_CHANNEL:
            raise ParameterError("channel", f"the load-driven mode fits a motion channel; {DRIVING_CHANNEL} drives the plate")
        rec.channel(DRIVING_CHANNEL)  # RecordError when the record has no force
        check_rate(f"record {rec.name}", rec.fs, DRIVEN_MIN_RATE_HZ, " of the load-driven mode")
        if from_record:
            raise ParameterError("soil", "the load-driven mode needs starting values: give a scenario or a soil model object")
    x = rec.channel(channel)
    fs, T = rec.fs, rec.dt
    refine = min(refine, starts)
    band = _resolve_band(band_limit, rec)
    band_order = _resolve_band_order(band_order, band_limit, band, rec)
    segs = _segments(rec, channel, drop, joint, window)
    if from_record:
        a0, b0 = segs[0][1], segs[0][2]
        soil = _record_start_soil(soil, device, x[a0:b0], fs, CHANNELS[channel])
    params = resolve_parameters(DEFAULT_FIT[soil.name] if parameters is None else parameters, soil, device, bounds)
    q = max(1, int(math.ceil(T / dt_max - 1e-9)))
    options = Options(dt=T / q, duration=0.04)
    if from_record:
        soil = _resolvable_start(soil, device, options)
    step_reason = ""
    if auto_step and not driven:  # a start stiffer than DT_MAX resolves: the largest step that resolves it
        limit, error = resolution_check(assemble(device, soil.coefficients(device.plate_radius)), options)
        if error is not None and _down(limit) >= MIN_DT:
            q = max(1, int(math.ceil(T / _down(limit) - 1e-9)))
            options = Options(dt=T / q, duration=0.04)
            step_reason = "stiff soil"
    try:
        check_inputs(device, soil, options)
    except ParameterError as e:
        if e.field not in ("simulation.dt", "soil.K_p"):
            raise
        # the user's starting values are stiffer than the fit's step resolves: name what the fit is told
        raise ParameterError("dt_max", f"the starting soil ({_values_text(soil)}) needs a finer step than the "
                             f"fit's {T / q:.3g} s ({e.message}): lower dt_max (fit.dt_max in a scenario), or start "
                             "from softer values") from None

    D = len(segs)
    n = int(max(b - a for _, a, b, _ in segs))
    sim_len = n
    if window is not None:  # a fixed length, so that records of one rate share one compiled fit
        n = max(n, int(round(PRE_WINDOW_S * fs)) + int(round(window * fs)))
        sim_len = int(round((window + SIM_MARGIN_S) * fs))
    data = np.zeros((D, n))
    mask = np.zeros((D, n), bool)
    force = np.zeros((D, n))
    load = np.zeros(D)
    t_imp0, t_start, t_box = [], [], []
    for d, (_, a, b, k1) in enumerate(segs):
        data[d, : b - a] = x[a:b]
        mask[d, : b - a] = True
        if driven:
            force[d, : b - a] = rec.channel(DRIVING_CHANNEL)[a:b]
            # the onset lies in the interval before the force's first loaded sample; the fit keeps it there:
            # earlier the force record shows no load, and in an earlier interval whose end sample is ~0 the
            # model does not depend on the onset at all (a flat cost, on which a chain stopped one interval
            # early at 10 kHz with K_p 7 % off)
            kf, rest, sd = _force_onset(force[d, : b - a], fs)
            # the model's force is the change from rest (its zero is the static equilibrium): a load cell's
            # reading at rest (an offset, or the weight of the parts above it) is removed; the cubic takes the
            # samples beyond 3 noise sd as loaded (driven.cubic_nodes)
            force[d, : b - a] -= rest
            load[d] = LOADED_SD * sd
            t_imp0.append((kf - 0.5) * T)
            t_box.append(((kf - 1 + EDGE) * T, (kf - EDGE) * T))
        elif CHANNELS[channel] == "zp":  # a displacement rises like (t - t_imp)^2: extrapolate from two crossings
            t_imp0.append(max(_quadratic_onset(x[a:b], fs), 0.0))
        else:
            # the 10 % crossing lies a few tenths of a ms after the impact (at once where the acceleration jumps
            # there: the design tries whole-interval shifts of this guess, DESIGN_SHIFT_S)
            t_imp0.append(max((k1 - 0.5) * T - 3e-4, 0.0))
        t_start.append(float(rec.time[a]))
    from .driven import default_substeps

    spec = Spec(params=params, n=n, sim_len=min(sim_len, n), drops=D, T=T, q=q, band=band, band_order=band_order,
                starts=starts, refine=refine,
                first_order=first_order, first_order_steps=first_order_steps if first_order is not None else 0,
                driven=bool(driven), substeps=default_substeps(fs) if driven else 1)
    _note_optimiser(spec)
    theta0 = np.array([p.encode(getattr(soil if p.section == "soil" else device, p.name)) for p in params])
    design = _design(params, theta0, starts)
    Dt = spec.n_time
    L = D * (1 + spec.n_free)  # offsets and the filter's start states: unbounded
    t_lo, t_hi = np.array(t_box).T if driven else (np.zeros(Dt), np.full(Dt, (n - 20) * T))
    lo = np.concatenate([[p.encode(p.low) for p in params], t_lo, np.full(L, -np.inf)])
    hi = np.concatenate([[p.encode(p.high) for p in params], t_hi, np.full(L, np.inf)])
    return Prepared(rec, channel, spec, data, mask, design, np.asarray(t_imp0), t_start, lo, hi, soil, device, band,
                    (float(ftol), float(xtol), float(gtol), float(max_iter)), force, load, auto_step, step_reason)


#: The last optax optimiser object seen for each fit setting (the Spec without it): see _note_optimiser.
_OPTIMISERS: dict = {}


def _note_optimiser(spec: Spec) -> None:
    """Warn when a fit setting comes back with a new optimiser object: the optimiser is part of the compiled
    program's key and optax compares optimisers by identity, so ``first_order=optax.adam(...)`` written in
    each call compiles the whole fit again (about 20 s) although nothing else changed."""
    if spec.first_order is None:
        return
    key = dataclasses.replace(spec, first_order=None)
    seen = _OPTIMISERS.get(key)
    if seen is not None and seen is not spec.first_order:
        warnings.warn("first_order: a new optimiser object compiles the fit again; build it once and pass the "
                      "same object to every fit", stacklevel=4)
    _OPTIMISERS[key] = spec.first_order


def _pad(p: Prepared, n: int) -> Prepared:
    """The same fit with its segments padded (masked) to n samples, so records of one rate batch together."""
    if n == p.spec.n:
        return p
    D = p.spec.drops
    data = np.zeros((D, n))
    mask = np.zeros((D, n), bool)
    force = np.zeros((D, n))
    data[:, : p.spec.n], mask[:, : p.spec.n], force[:, : p.spec.n] = p.data, p.mask, p.force
    return dataclasses.replace(p, spec=dataclasses.replace(p.spec, n=n), data=data, mask=mask, force=force)


def _run_batch(items: list) -> list:
    """Fit Prepared items that share one Spec (one item: the single-record program of :func:`fit`; more: one
    vmapped program); returns their FitResults. Safe to call from several threads once the item's programs
    are compiled (:func:`_fit_grouped`)."""
    spec = items[0].spec
    stack = lambda name: jnp.asarray(np.stack([getattr(p, name) for p in items]))  # noqa: E731
    soil, device = items[0].soil, items[0].device
    # an optax optimiser is a closure with no lasting name: such a fit is traced in every process
    key = None if spec.first_order is not None else repr(spec)
    if len(items) == 1:
        p = items[0]
        args = (_obs(p), soil, device, jnp.asarray(p.design), jnp.asarray(p.t_imp0), jnp.asarray(p.lo),
                jnp.asarray(p.hi))
        core = partial(_fit_core, spec)
        out = (_programs.cached("fit", core, key, args) or core)(*args)
        outs = [jax.tree.map(np.asarray, out)]
    else:
        obs = jax.tree.map(lambda *x: jnp.stack(x), *[_obs(p) for p in items])
        args = (obs, soil, device, stack("design"), stack("t_imp0"), stack("lo"), stack("hi"))
        batch = partial(_fit_batch, spec)
        out = (_programs.cached("fit_batch", batch, key, args) or batch)(*args)
        out = jax.tree.map(np.asarray, out)
        outs = [jax.tree.map(lambda x: x[i], out) for i in range(len(items))]
    results = [_report(p.record, p.channel, p.spec, o, p.data, p.mask, p.soil, p.device, p.t_start, p.band, p.force,
                       p.load) for p, o in zip(items, outs)]
    return [dataclasses.replace(r, step_refined=True, step_reason=p.step_reason) if p.step_reason else r
            for p, r in zip(items, results)]


@partial(jax.jit, static_argnames=("spec",))
def _fit_batch(spec, obs, soil, device, design, t_imp0, lo, hi):
    return jax.vmap(lambda o, *a: _fit_core(spec, o, soil, device, *a))(obs, design, t_imp0, lo, hi)


def _obs(p: "Prepared") -> dict:
    """The traced part of a prepared fit: data, mask, channel index and stopping tolerances."""
    return dict(data=jnp.asarray(p.data), mask=jnp.asarray(p.mask), chan=jnp.asarray(SIM_SERIES.index(CHANNELS[p.channel])),
                tol=jnp.asarray(p.tol, dtype=jnp.float64), force=jnp.asarray(p.force), load=jnp.asarray(p.load))


def fit(record, scenario=None, **kwargs) -> FitResult:
    """Fit soil (and device) parameters to a record; see the module docstring for the method.

    record: a path or a :class:`~lfwd_jax.records.Record`. scenario: a :class:`~lfwd_jax.scenario.Scenario`
    (or give ``soil`` and ``device``): its soil model and values are the model and the starting values; a
    soil model *name* (``soil="sawtooth+nearfield"``) takes its starting moduli from the record instead.
    parameters: names to fit (default per model: E_dyn_l, E_dyn_u, K_p for sawtooth+nearfield; also
    poisson, density and device fields such as device.drop_height).
    channel: the record column to fit (default: plate acceleration, else the first channel present).
    drop: which drop of a multi-drop record (default the first); ``joint=True`` fits all drops together.
    band_limit: "record" (apply the filter the record's metadata names), a (low, high) pair in Hz or a
    :class:`~lfwd_jax.sensor.BandLimit` (with its order), True
    (the paper's 8-100 Hz unless the record names one) or None. band_order: the filter's Butterworth order
    (1..8, of each part; default: the BandLimit's, else the record's ``# band_order`` line, else 2). window [s]: fitted span after the impact
    onset (None: the whole segment). dt_max [s]: largest simulation step (q = ceil(T / dt_max) substeps);
    default DT_MAX = 1e-4 s, and where the estimate then has a near field stiffer than STIFF_NEARFIELD times
    the cone's K, or a soil that step does not resolve, the fit is made again with steps of at most STIFF_DT
    = 2e-5 s (or the resolution check's limit), from its estimate (its result says so: ``step_refined``,
    ``step_reason``). A given dt_max is kept, with a warning in those cases.
    starts / refine: size of the global design and number of Levenberg-Marquardt chains (twice that run:
    from the first guess of the impact times and from the best shift of it); max_iter, ftol,
    xtol, gtol: stopping criteria; bounds: {name: (low, high)}; first_order: an optax optimiser run for
    first_order_steps before Levenberg-Marquardt (pass the same object to every call: a new one compiles
    again). driven: load-driven mode - the record's buffer_force_N column drives the plate
    (:func:`lfwd_jax.driven.run_driven`) from the fitted onset of the force (the impact time) and a motion
    channel is fitted.

    Returns a :class:`FitResult`; raises RecordError/ParameterError (one line) for bad input.

    >>> res = lf.fit("record.csv", lf.load("scenario.toml"))  # doctest: +SKIP
    >>> print(res.summary())  # doctest: +SKIP

    The scenario's ``[fit]`` section (:data:`FIT_SECTION`) gives defaults for these arguments.
    """
    kwargs, from_section = fit_options(scenario, kwargs)
    try:
        prepared = prepare(record, scenario, **kwargs)
    except ParameterError as e:
        raise _named(e, from_section) from None
    res = _run_batch([prepared])[0]
    refit = _refit_step(res, prepared)
    if refit is not None:
        fine = _fine_prepared(prepared, scenario, kwargs, refit[0], res)
        if fine is not None:
            res = _finer_of(res, _run_batch([fine])[0], refit[1])
    return res


#: What a refit's reason (FitResult.step_reason) means, for the summary.
_REASON_TEXT = {
    "stiff near field": f"the fitted near field is stiff (K_p > {STIFF_NEARFIELD:g} x the cone's K)",
    "stiff soil": "the default step does not resolve the fitted soil (its stiffest or fastest decaying mode)",
}


def _refit_step(res: FitResult, p: Prepared) -> tuple[float, str] | None:
    """``(dt_max, reason)`` for a fit at the default step (dt_max not given) whose estimate needs finer steps,
    None where its step stands.

    - "stiff near field": a near field stiffer than STIFF_NEARFIELD times the cone's loading stiffness, at a
      step above STIFF_DT, needs STIFF_DT. Its node then reacts within microseconds, and the samples right
      after each switch are not resolved at 0.1 ms: on 24 reference records of a soil with K_p = 1e11 N/m
      (about 5000 K) at 10 kHz, E_dyn_u's interval held the truth in 20 and K_p's in 12; refitted with steps
      of 2e-5 s, in 23 and 23 (docs/fit.md, Limits).
    - "stiff soil": a soil whose stiffest or fastest decaying mode the step does not resolve
      (:func:`lfwd_jax.solver.resolution_check`, such as E_dyn_l above about 1 GPa at 0.1 ms) needs the
      check's limit.

    The finer of the two is taken; none below MIN_DT (the fit then keeps its warning). The load-driven mode
    steps at T / substeps whatever dt_max, so it is never refitted. Nor is a fit that explains none of its
    record (R^2 <= 0, a failed fit: a record of noise alone, which the coarse fit ended in a stiff soil and the
    refit, a second compile, could only fail again)."""
    if not p.auto_step or p.spec.driven or res is None or res.soil is None:
        return None
    if _explains_none(res.r_squared):
        return None
    co = res.soil.coefficients(res.device.plate_radius)
    step, reason = p.spec.step, None
    if _unresolved_nearfield(co, step):
        step, reason = STIFF_DT, "stiff near field"
    limit, error = resolution_check(assemble(res.device, co), p.spec.options())
    if error is not None and _down(limit) < step:
        step, reason = _down(limit), "stiff soil"
    if reason is None or step < MIN_DT:
        return None
    return step, reason


def _unresolved_nearfield(co, step: float) -> bool:
    """True where the soil coefficients ``co`` have a near field stiffer than STIFF_NEARFIELD times the cone's
    loading stiffness and ``step`` [s] is above STIFF_DT: the fit's warning, and its refit where dt_max was not
    given (:func:`_refit_step`)."""
    return bool(co.nearfield) and float(co.K_p) > STIFF_NEARFIELD * float(co.K_l) and step > STIFF_DT * (1 + 1e-9)


def _fine_prepared(p: Prepared, scenario, kwargs: dict, dt_max: float, coarse: FitResult) -> Prepared | None:
    """The fit of ``p`` set up again with steps of at most ``dt_max`` [s], started from the ``coarse`` fit's
    estimate with one start (its multi-start found the basin) in the same bounds and without a first-order
    stage; from the user's start where that cannot be set up, and None where neither can (the coarse result,
    with its warning, then stands). On 24 records with a stiff near field (docs/fit.md, Limits) the refits
    took 133 s instead of 379 s from the user's start with its 24 starts, their intervals held the truth as
    often, and their residuals were at most 1e-5 larger (and up to 8e-4 smaller)."""
    fine = {**kwargs, "dt_max": dt_max}
    local = {**fine, "soil": coarse.soil, "device": coarse.device, "starts": 1, "refine": 1, "first_order": None,
             "first_order_steps": 0, "bounds": {q.name: (q.low, q.high) for q in p.spec.params}}
    for kw in (local, fine):
        try:
            return prepare(p.record, scenario, **kw)
        except ParameterError:
            pass
    return None


def _finer_of(coarse: FitResult, fine: FitResult, reason: str) -> FitResult:
    """The refit at the finer step, marked as such (``reason``: see :func:`_refit_step`); the coarse fit where
    only it converged (with a warning that says the refit failed)."""
    if fine.converged or not coarse.converged:
        # the refit has one start: the coarse fit's multi-start is what saw another minimum
        other = [w for w in coarse.warnings if w.startswith("another local minimum") and w not in fine.warnings]
        return dataclasses.replace(fine, step_refined=True, step_reason=reason, warnings=fine.warnings + other)
    return dataclasses.replace(coarse, warnings=coarse.warnings + [
        f"the refit with steps of {fine.step_s:.3g} s for the {reason} did not converge ({fine.message})"])


@dataclasses.dataclass(frozen=True)
class BatchResult(CsvOutput):
    """Fits of many records: ``results`` (FitResult or None) and ``errors`` (message or None) per record."""

    names: list
    results: list
    errors: list

    def rows(self) -> list:
        """One dict per record: name, status, estimates with intervals, quality (the summary CSV's rows)."""
        rows = []
        for name, res, err in zip(self.names, self.results, self.errors):
            row = {"record": name}
            if res is None:
                row.update(status="error", error=err)
            else:
                row.update(status="ok" if res.converged else "not converged", error="" if res.converged else res.message)
                for k, v in res.parameters.items():
                    row[k] = v
                    row[f"{k}_ci95_low"], row[f"{k}_ci95_high"] = res.ci95[k]
                ev = res.evaluation or {}  # the fitted model's figures (none for a failed fit)
                for k in EVALUATION_FIGURES:
                    row[k] = ev.get(k)
                    row[f"{k}_ci95_low"], row[f"{k}_ci95_high"] = ev.get("ci95", {}).get(k, (None, None))
                row["impact_time_s"] = res.impact_time_s[0]
                row["rms_residual"] = res.rms_residual
                row["rms_residual_unit"] = res.unit
                row["r_squared"] = res.r_squared
                row["iterations"] = res.iterations
                row["step_s"] = res.step_s
                row["warnings"] = " | ".join(res.warnings)
            rows.append(row)
        return rows

    def write_csv_to(self, path) -> None:
        import csv

        rows = self.rows()
        cols = list(dict.fromkeys(k for r in rows for k in r))
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            for r in rows:
                w.writerow({k: (_csv_value(r.get(k))) for k in cols})

    def __repr__(self) -> str:
        return self.summary()

    def summary(self) -> str:
        """One line per record: status, estimates and R², or the error."""
        ok = sum(1 for r in self.results if r is not None and r.converged)
        lines = [f"{len(self.names)} records: {ok} fitted, {len(self.names) - ok} failed"]
        for row, res in zip(self.rows(), self.results):  # rows in the order of the records (names may repeat)
            if row["status"] == "error":
                lines.append(f"  {row['record']}: ERROR {row['error']}")
            else:
                est = ", ".join(f"{k} = {row[k]:.4g}" for k in res.parameters)
                evd = f", Evd = {row['Evd_MN_m2']:.4g} MN/m²" if row.get("Evd_MN_m2") is not None else ""
                step = f", steps of {res.step_s:.3g} s ({res.step_reason})" if res.step_refined else ""
                lines.append(f"  {row['record']}: {row['status']}, {est}{evd}, R^2 = {row['r_squared']:.4f}{step}")
        return "\n".join(lines)


def _csv_value(v):
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return "" if v is None else v


def fit_many(records, scenario=None, *, chunk: int = 32, progress: bool = True, vmap: bool | None = None,
             workers: int | None = None, **kwargs) -> BatchResult:
    """Fit many records (a site survey), each as :func:`fit` fits it.

    How the records are run (:func:`_fit_grouped`): on a CPU (``vmap=None``, the default there, or
    ``vmap=False``) one record at a time with the compiled program of :func:`fit`, ``workers`` records at once
    in threads (default: the CPU cores this process may use); on an accelerator (``vmap=None`` there, or
    ``vmap=True``) vmapped in chunks of ``chunk`` records of the same setting. A vmapped chunk runs its
    Levenberg-Marquardt loop until the slowest chain of any of its records has stopped, which on a CPU cost
    342 ms per record against 130 ms for the threads (docs/fit.md), and it compiles a program of its own.
    The records of one setting are padded (masked) to the longest of them; where they have one length, as
    a survey's records of one device do, each gets the numbers :func:`fit` gives it, to the last bit.

    A record that cannot be read or fitted gets its error in the result; every other record is still fitted.
    A progress bar (tqdm) is shown when ``progress`` and the output is a terminal. The scenario's ``[fit]``
    section gives defaults for the keyword arguments, as in :func:`fit`.
    """
    from tqdm.auto import tqdm

    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ParameterError("chunk", f"must be an integer >= 1, got {chunk!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ParameterError("workers", f"must be an integer >= 1 or None, got {workers!r}")
    vmapped = jax.default_backend() != "cpu" if vmap is None else bool(vmap)
    run = dict(chunk=chunk, vmapped=vmapped, workers=workers or _cpu_cores())
    kwargs, from_section = fit_options(scenario, kwargs, caller="fit_many")
    names = [r.name if isinstance(r, Record) else str(r) for r in records]
    results, errors = [None] * len(names), [None] * len(names)
    # settings that do not depend on a record are checked once: a bad one is not a bad record
    defaults = inspect.signature(prepare).parameters
    try:
        _settings(*(kwargs.get(k, defaults[k].default)
                    for k in ("starts", "refine", "max_iter", "window", "dt_max", "band_limit", "band_order")))
        soil, device, from_record = _model_setup(scenario, kwargs.get("soil"), kwargs.get("device"))
        if not from_record:
            fitted = kwargs.get("parameters")
            resolve_parameters(DEFAULT_FIT[soil.name] if fitted is None else fitted, soil, device, kwargs.get("bounds"))
        if kwargs.get("channel") is not None and si_column(kwargs["channel"]) not in CHANNELS:
            raise ParameterError("channel", f"must be one of {', '.join(CHANNELS)}, got {kwargs['channel']!r}")
    except ParameterError as e:
        raise _named(e, from_section) from None
    prepared = {}
    for i, r in enumerate(records):
        try:
            prepared[i] = prepare(r, scenario, **kwargs)
        except ParameterError as e:
            errors[i] = str(_named(e, from_section))
    bar = tqdm(total=len(prepared), desc="fitting", unit="record", disable=not progress)
    for i, res in _fit_grouped(prepared, bar, **run).items():
        results[i] = res
    # the records whose estimate needs finer steps (a stiff near field or soil), fitted again with them (see fit)
    refits = {i: _refit_step(results[i], p) for i, p in prepared.items()}
    fine = {i: _fine_prepared(p, scenario, kwargs, refits[i][0], results[i]) for i, p in prepared.items()
            if refits[i] is not None}
    fine = {i: p for i, p in fine.items() if p is not None}
    if fine:
        bar.total += len(fine)
        bar.refresh()
        for i, res in _fit_grouped(fine, bar, **run).items():
            results[i] = _finer_of(results[i], res, refits[i][1])
    bar.close()
    return BatchResult(names=names, results=results, errors=errors)


def _cpu_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _fit_grouped(prepared: dict, bar, chunk: int, vmapped: bool, workers: int) -> dict:
    """FitResults of Prepared fits {index: Prepared}, grouped by setting, each group's records padded to one
    length (one compiled program per group).

    ``vmapped``: chunks of ``chunk`` records in one vmapped program (the last chunk padded to the same shape).
    Otherwise each record by the single-record program, the program of :func:`fit` (the same numbers): the
    group's first record alone (it compiles the programs), then the rest in ``workers`` threads. XLA runs
    one program call on one core, and a thread waiting for its call holds no lock, so two threads on two
    cores fit two records at once; a vmapped loop instead runs every record of its chunk until the slowest
    has stopped."""
    groups, results = {}, {}
    for i, p in prepared.items():
        key = dataclasses.replace(p.spec, n=0)
        groups.setdefault(key, []).append(i)
    for idx in groups.values():
        n = max(prepared[i].spec.n for i in idx)
        if not vmapped:
            def one(i):
                res = _run_batch([_pad(prepared[i], n)])[0]
                bar.update(1)
                return res

            results[idx[0]] = one(idx[0])
            rest = idx[1:]
            if workers > 1 and len(rest) > 1:
                from concurrent.futures import ThreadPoolExecutor

                with ThreadPoolExecutor(max_workers=min(workers, len(rest))) as pool:
                    results.update(zip(rest, pool.map(one, rest)))
            else:
                results.update((i, one(i)) for i in rest)
            continue
        for c in range(0, len(idx), chunk):
            part = idx[c:c + chunk]
            items = [_pad(prepared[i], n) for i in part]
            if len(items) < chunk and len(idx) > chunk:  # keep one compiled shape: pad the last chunk
                items = items + [items[-1]] * (chunk - len(items))
            for i, res in zip(part, _run_batch(items)):
                results[i] = res
            bar.update(len(part))
    return results


def _design(params, theta0, starts: int) -> np.ndarray:
    """Multi-start design: the start itself, then a Halton design in the box around it (clipped to bounds)."""
    P = len(params)
    pts = _halton(max(starts - 1, 0), P) if starts > 1 else np.zeros((0, P))
    rows = [theta0]
    for h in pts:
        row = []
        for p, c, hj in zip(params, theta0, h):
            if p.transform == "logit_half":
                val = p.encode(0.05 + 0.44 * hj)
            else:
                f = DESIGN_FACTOR.get(p.name, 2.0)
                val = c + (2 * hj - 1) * math.log(f)
            row.append(np.clip(val, p.encode(p.low), p.encode(p.high)))
        rows.append(np.array(row))
    return np.array(rows[:starts])


#: Largest order of the autoregressive model of the residuals (the intervals' noise model, docs/fit.md).
AR_MAX_ORDER = 30


def residual_autocorrelation(r, mask, max_order: int = AR_MAX_ORDER):
    """``(order, rho)``: an autoregressive model AR(p) of the fit's residuals and its autocorrelation rho[k] at
    lags k = 0 .. n - 1 samples (rho[0] = 1).

    r, mask: (drops, n) residuals (zero where not fitted) and the fitted samples. The drops are segments of one
    noise process, independent of each other: the sample autocovariances c_k = sum_t r_t r_(t+k) / N are
    pooled over them (N fitted samples in all; the biased estimate, which keeps the model stationary). The
    AR(p) coefficients solve the Yule-Walker equations (Levinson-Durbin recursion) for p = 0 .. max_order
    (at most N / 10), and p is the one with the least Bayesian information criterion N ln v_p + p ln N (v_p the
    innovation variance), so that independent noise gives p = 0 and rho = (1, 0, 0, ...). The model's
    autocorrelation equals the sample one up to lag p and continues by the AR recursion beyond it.
    """
    r = np.where(mask, np.asarray(r, float), 0.0)
    D, n = r.shape
    N = int(np.sum(mask))
    top = int(min(max_order, N // 10, n - 1))
    c = np.array([np.sum(r[:, : n - k] * r[:, k:]) for k in range(top + 1)]) / max(N, 1)
    rho = np.zeros(n)
    rho[0] = 1.0
    if top < 1 or not c[0] > 0:
        return 0, rho
    phi, v = np.zeros(0), c[0]
    best = (N * math.log(v), 0, phi)
    for p in range(1, top + 1):  # Levinson-Durbin: the AR(p) fit from the AR(p - 1) one
        k = (c[p] - phi @ c[p - 1:0:-1]) / v
        if not abs(k) < 1.0:
            break
        phi = np.concatenate([phi - k * phi[::-1], [k]])
        v = v * (1.0 - k * k)
        bic = N * math.log(v) + p * math.log(N)
        if bic < best[0]:
            best = (bic, p, phi)
    _, order, phi = best
    if order == 0:
        return 0, rho
    rho[: order + 1] = c[: order + 1] / c[0]
    for k in range(order + 1, n):
        rho[k] = phi @ rho[k - 1::-1][:order]  # rho_k = sum_j phi_j rho_(k-j)
    return order, rho


def _correlate(J, drops: int, rho):
    """R J, (drops, n, p), for R the Toeplitz matrix rho[|i - j|] of a drop's n samples (independent drops):
    each column convolved with rho over lags -(n - 1) .. n - 1 by FFT on a grid of at least 2 n - 1 points
    (no wrap-around), so no n x n matrix is formed."""
    n = len(rho)
    Jd = np.asarray(J, float).reshape(drops, n, -1)
    L = 1 << (2 * n - 1).bit_length()
    kernel = np.zeros(L)
    kernel[:n] = rho
    kernel[L - n + 1:] = rho[:0:-1]  # negative lags
    return np.fft.irfft(np.fft.rfft(kernel)[None, :, None] * np.fft.rfft(Jd, n=L, axis=1), n=L, axis=1)[:, :n]


def correlated_information(J, drops: int, rho):
    """J^T R J for residuals correlated as rho (:func:`residual_autocorrelation`) within each drop and
    independent between drops: R is the Toeplitz matrix rho[|i - j|] of a drop's n samples, J is (drops n, p)
    (R J by :func:`_correlate`)."""
    Jd = np.asarray(J, float).reshape(drops, len(rho), -1)
    B = np.einsum("dti,dtj->ij", Jd, _correlate(J, drops, rho))
    return 0.5 * (B + B.T)


def chain_noise(r, J, mask, G, rho_f):
    """``(a, b)``: the variances of noise that went through the band limit (autocorrelation rho_f,
    :func:`lfwd_jax.sensor.noise_autocorrelation`) and of independent noise added after it, in the residuals
    r (drops, n) of a least-squares fit with Jacobian J (drops n, p), G = (J^T J)^-1 and fitted samples mask.

    The fit absorbs part of the noise: to first order the residual is (M - H) e, with H = J G J^T the hat
    matrix and M the mask, so its autocovariance at lag k summed over the fitted pairs is, for noise of
    covariance a R_f + b I,  E[c_k] = a alpha_k + b beta_k  with  alpha_k = sum of the k-th diagonal of
    (M - H) R_f (M - H)  and  beta_k that of (M - H) (M - H), both of J alone (lagged cross products of J and
    R_f J). a and b >= 0 are the least-squares solution of these moment equations over the lags 0 .. L
    (L: where rho_f has fallen to 0.5, at least 1). The residuals' own autocorrelation would not do: band-
    limited noise has few degrees of freedom in a record (its band times the record's length), the fit takes
    a large share of them (its pulse lies in the same band), and what is left decorrelates faster than the
    noise did (docs/fit.md, Uncertainty)."""
    a, b, _ = _chain_moments(r, J, mask, G, rho_f, _half_lag(rho_f, np.shape(r)[1]))
    return a, b


def chain_noise_shape(r, J, mask, G, shapes, by_likelihood=()):
    """``(i, a, b)``: which of the candidate autocorrelations ``shapes`` of the filtered noise (a list of
    rho_f, e.g. the band limit's and the band limit's followed by the device's integration,
    :func:`lfwd_jax.sensor.noise_autocorrelation`) describes the residuals r best, and that shape's (a, b) of
    :func:`chain_noise`, or for a shape whose index is in ``by_likelihood`` its (a, b) at the maximum of the
    restricted likelihood (:func:`noise_shape_likelihood` with ``mix``; an a below 1e-6 of a + b, the grid's
    end, is 0). The fit takes the likelihood's for every shape: it uses every fitted sample, where the moment
    equations use the residuals' autocovariance at the few lags before rho_f falls to 0.5, which a record
    holds with a handful of degrees of freedom. On reference records the parameters' sd were then too small
    by up to 1.35 times (5 kHz acceleration) and 1.5 times (device-integrated velocity), with the likelihood's
    0.83-1.21 times their scatter (docs/fit.md, Uncertainty).

    The shapes are compared by their restricted (REML) likelihood, :func:`noise_shape_likelihood`, each at
    its best mix of filtered and independent noise. The moment equations of :func:`chain_noise` cannot tell
    the shapes apart: they use the residuals' autocovariance at a few lags, which a record holds with a
    handful of degrees of freedom (16 device-integrated and 16 geophone velocity records of the medium soil at
    5 kHz: 8 and 13 chose the right shape by the moment equations' misfit, all 32 by the likelihood, by 114-320
    in log-likelihood; docs/fit.md).
    One shape: no comparison."""
    i, fits = 0, None
    if len(shapes) > 1 or by_likelihood:
        fits = [noise_shape_likelihood(r, J, mask, rho, mix=True) for rho in shapes]
        i = int(np.argmax([ll for ll, _, _ in fits]))
    if i in by_likelihood:
        _, a, b = fits[i]
        return i, (0.0 if a < 1e-6 * (a + b) else a), b
    a, b = chain_noise(r, J, mask, G, shapes[i])
    return i, a, b


REML_MAX_SAMPLES = 2048  # noise_shape_likelihood decomposes a drop's n x n correlation: ~1 s at 2048, 7 s at 4096 here


def noise_shape_likelihood(r, J, mask, rho, mix: bool = False):
    """The largest restricted (REML) log-likelihood of the residuals r (drops, n) of a least-squares fit with
    Jacobian J (drops n, p) over noise of covariance s ((1 - f) R + f I), R the Toeplitz matrix rho[|i - j|]
    of a drop's fitted samples (independent drops), s > 0 and the independent share f in [1e-12, 1 - 1e-12]
    (a grid in logit f, refined by golden-section search next to its best point; s in closed form). REML
    counts the residuals' p fewer degrees of freedom, so that the likelihood is that of the residuals
    themselves, not of the noise before the fit:
    -2 ln L = (N - p) ln(q / (N - p)) + ln det((1 - f) R + f I) + ln det(A) + N - p + const, with A = J^T
    Sigma^-1 J and q = r^T Sigma^-1 r - (J^T Sigma^-1 r)^T A^-1 J^T Sigma^-1 r for s = 1, whose maximum is at
    s = q / (N - p). Each drop's R is decomposed once (numpy's eigh), after which a point costs O(n p^2). A
    drop of more than ``REML_MAX_SAMPLES`` fitted samples uses its first that many. Only differences between
    shapes matter. ``mix``: return ``(log-likelihood, a, b)``, the variances a = s (1 - f) of the noise of
    correlation rho and b = s f of the independent noise at the maximum (the estimate
    :func:`chain_noise_shape` uses for the device-integrated shape)."""
    r = np.asarray(r, float)
    D, n = r.shape
    Jd = np.asarray(J, float).reshape(D, n, -1)
    used = np.any(Jd * np.asarray(mask)[:, :, None] != 0, axis=(0, 1))  # columns of this fit's unknowns
    parts = []
    for d in range(D):
        idx = np.flatnonzero(mask[d])[:REML_MAX_SAMPLES]
        if not len(idx):
            continue
        mu, U = np.linalg.eigh(rho[np.abs(np.subtract.outer(idx, idx))])
        parts.append((np.maximum(mu, 0.0), U.T @ Jd[d, idx][:, used], U.T @ r[d, idx]))
    N = sum(len(mu) for mu, _, _ in parts)
    p = int(np.sum(used))
    if N <= p:
        return (0.0, 0.0, 0.0) if mix else 0.0

    def loglik(x):  # (ln L, s) at logit f = x
        f = 1.0 / (1.0 + math.exp(-x))
        logdet, A, g, c = 0.0, np.zeros((p, p)), np.zeros(p), 0.0
        for mu, X, y in parts:
            lam = (1.0 - f) * mu + f
            w = 1.0 / lam
            logdet += float(np.sum(np.log(lam)))
            A += X.T @ (X * w[:, None])
            g += X.T @ (w * y)
            c += float(y @ (w * y))
        sign, logdet_A = np.linalg.slogdet(A)
        q = c - float(g @ np.linalg.lstsq(A, g, rcond=None)[0])
        if sign <= 0 or not q > 0:
            return -np.inf, 0.0
        return -0.5 * ((N - p) * math.log(q / (N - p)) + logdet + logdet_A + (N - p)), q / (N - p)

    grid = np.linspace(-27.6, 27.6, 97)  # f in 1e-12 .. 1 - 1e-12
    values = [loglik(x)[0] for x in grid]
    k = int(np.argmax(values))
    best = float(values[k])
    if not mix:
        return best
    if not np.isfinite(best):
        return best, 0.0, 0.0
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    ratio = 0.5 * (math.sqrt(5.0) - 1.0)
    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = loglik(x1)[0], loglik(x2)[0]
    for _ in range(40):  # golden section on the bracket around the grid's best point
        if f1 >= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - ratio * (hi - lo)
            f1 = loglik(x1)[0]
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + ratio * (hi - lo)
            f2 = loglik(x2)[0]
    x = 0.5 * (lo + hi)
    value, scale = loglik(x)
    if not value >= best:  # the grid point itself
        x, (value, scale) = grid[k], loglik(grid[k])
    f = 1.0 / (1.0 + math.exp(-x))
    return float(value), scale * (1.0 - f), scale * f


def _half_lag(rho_f, n: int) -> int:
    """The lags of the moment equations: up to where rho_f has fallen to 0.5 (at least 1, at most n - 1)."""
    return int(min(max(np.sum(rho_f[1:] >= 0.5), 1), n - 1))


def _chain_moments(r, J, mask, G, rho_f, L: int):
    """(a, b, misfit) of :func:`chain_noise`'s moment equations over the lags 0 .. L; the misfit is their
    residual sum of squares at the solution (a, b >= 0: the unconstrained one, or the better boundary)."""
    r = np.where(mask, np.asarray(r, float), 0.0)
    D, n = r.shape
    Jd = np.asarray(J, float).reshape(D, n, -1)
    Q = _correlate(J, D, rho_f) * mask[:, :, None]  # M R_f J
    W_f = G @ np.einsum("dti,dtj->ij", Jd, Q) @ G
    W_i = G @ np.einsum("dti,dtj->ij", Jd, Jd) @ G
    m = mask.astype(float)
    rows, c = [], []
    for k in range(L + 1):
        def lag(A, B):  # sum_i A_i^T B_(i+k) over the pairs of each drop, (p, p)
            return np.einsum("dti,dtj->ij", A[:, : n - k], B[:, k:])
        JJ = lag(Jd, Jd)
        pairs = float(np.sum(m[:, : n - k] * m[:, k:]))
        alpha = pairs * rho_f[k] - np.sum(G * lag(Jd, Q)) - np.sum(G * lag(Q, Jd)) + np.sum(W_f * JJ)
        beta = (pairs if k == 0 else 0.0) - 2.0 * np.sum(G * JJ) + np.sum(W_i * JJ)
        rows.append((alpha, beta))
        c.append(float(np.sum(r[:, : n - k] * r[:, k:])))
    A, c = np.array(rows), np.array(c)
    best = (np.inf, 0.0, 0.0)
    sol = np.linalg.lstsq(A, c, rcond=None)[0]
    candidates = [tuple(sol)] if np.all(sol >= 0) else []
    for j in (0, 1):  # the boundaries a = 0 or b = 0
        col = A[:, j]
        v = max(float(col @ c) / float(col @ col), 0.0) if col @ col > 0 else 0.0
        candidates.append((v, 0.0) if j == 0 else (0.0, v))
    for a, b in candidates:
        res = float(np.sum((A @ np.array([a, b]) - c) ** 2))
        if res < best[0]:
            best = (res, float(a), float(b))
    return best[1], best[2], best[0]


def effective_dof(J, mask, G, rho) -> float:
    """Satterthwaite's degrees of freedom nu = tr(P S)^2 / tr((P S)^2) of the residual sum of squares, for noise
    correlated as rho (Toeplitz within each drop, independent drops) and P = M - J G J^T the residual maker
    of the fit (M the mask of fitted samples, G = (J^T J)^-1). The variance estimate then scatters like
    sigma^2 chi^2_nu / nu, and the intervals use Student's t with nu degrees of freedom. Independent noise
    gives nu = N - p; band-limited noise far fewer: its band times the record's length, less what the fit
    takes (about 4-12 for the 8-100 Hz chain and a 70 ms record). All traces are of p x p matrices or sums over
    lags, with M S J by FFT (:func:`_correlate`):  tr(P S) = sum(M) - tr(G B),  tr((P S)^2) = sum_(ij)
    m_i m_j rho_(i-j)^2 - 2 tr(G Q^T Q) + tr(G B G B),  with Q = M S J and B = J^T S J."""
    D, n = mask.shape
    Jd = np.asarray(J, float).reshape(D, n, -1)
    Q = _correlate(J, D, rho) * mask[:, :, None]
    B = np.einsum("dti,dtj->ij", Jd, Q)
    m = mask.astype(float)
    L = 1 << (2 * n - 1).bit_length()
    pairs = np.sum(np.fft.irfft(np.abs(np.fft.rfft(m, n=L, axis=1)) ** 2, n=L, axis=1)[:, :n], axis=0)
    weights = np.where(np.arange(n) == 0, 1.0, 2.0) * np.maximum(pairs, 0.0)
    GB = G @ B
    first = float(np.sum(m)) - float(np.trace(GB))
    second = float(weights @ rho ** 2) - 2.0 * float(np.sum(G * (np.einsum("dti,dtj->ij", Q, Q)))) + float(np.sum(GB * GB.T))
    return first * first / second if second > 0 and first > 0 else 1.0


def student_t_quantile(prob: float, nu: float) -> float:
    """The quantile of Student's t distribution with nu > 0 degrees of freedom (nu need not be an integer):
    Newton's method on its distribution function, the density integrated by Simpson's rule. Above nu = 1e7 the
    normal quantile."""
    z = statistics.NormalDist().inv_cdf(prob)
    if nu > 1e7:
        return z
    c = math.exp(math.lgamma(0.5 * (nu + 1)) - math.lgamma(0.5 * nu)) / math.sqrt(nu * math.pi)

    def density(x):
        return c * (1.0 + x * x / nu) ** (-0.5 * (nu + 1))

    t = z
    for _ in range(60):
        x = np.linspace(0.0, t, 2001)
        f = density(x)
        cdf = 0.5 + (t / 6000.0) * (f[0] + f[-1] + 4 * np.sum(f[1:-1:2]) + 2 * np.sum(f[2:-1:2]))
        step = (cdf - prob) / float(density(t))
        t = max(t - step, 0.5 * t)
        if abs(step) < 1e-12 * t:
            break
    return float(t)


def _explains_none(r2: float) -> bool:
    """True where a fit's R^2 is not above 0 (or not finite): its model explains none of the record, and the fit
    failed (:func:`_report`'s warning; :func:`_refit_step` makes no refit of it)."""
    return not (np.isfinite(r2) and r2 > 0)


def _report(rec, channel, spec: Spec, out, data, mask, soil, device, t_start, band, force=None, load=None) -> FitResult:
    P, D = spec.n_theta, spec.drops
    code = int(out["code"])
    converged = code in _CONVERGED_CODES
    r, J, u = out["r"], out["J"], out["u"]
    r_plain = out.get("r_plain", r)  # unweighted (the weighted r scales the sample next to a stop, _stop_weight)
    m = int(mask.sum())
    p_all = spec.n_u
    dof = max(m - p_all, 1)
    ssr = float(r @ r)
    sigma2 = ssr / dof
    warnings = []
    JtJ = J.T @ J
    dscale = np.sqrt(np.maximum(np.diag(JtJ), 1e-300))
    Hs = JtJ / np.outer(dscale, dscale)
    # correlated residuals (a band-limited record's filtered noise, a systematic misfit): the covariance of the
    # least-squares estimate is the sandwich sigma^2 (J^T J)^-1 J^T R J (J^T J)^-1, R the residuals' correlation
    ar_order, rho = residual_autocorrelation(np.reshape(r, (D, -1)), mask)
    chain, integrated = None, None
    try:
        cond = float(np.linalg.cond(Hs))
        Hinv = np.linalg.pinv(Hs, rcond=1e-15)
        G = Hinv / np.outer(dscale, dscale)  # (J^T J)^-1
        cov_white = G * sigma2
        if spec.band is not None:
            # a band-limited record: sensor noise before the chain plus independent noise after it, its two
            # variances at the maximum of the residuals' restricted likelihood (noise_shape_likelihood; until
            # 2026-12-24 moment equations, chain_noise, whose sd were up to 1.5x too small). A velocity may be
            # the device's integral of its band-limited acceleration (sensor.displayed_velocity), whose noise is
            # the filtered noise integrated: both shapes are offered, the likelihood chooses
            chain_band = BandLimit(spec.band[0], spec.band[1], spec.band_order)
            shapes = [noise_autocorrelation(1.0 / spec.T, chain_band, spec.n)]
            if CHANNELS[channel] == "vp" and chain_band.low_hz is not None:
                shapes.append(noise_autocorrelation(1.0 / spec.T, chain_band, spec.n, integrated=True))
            shape, a, b = chain_noise_shape(np.reshape(r, (D, -1)), J, mask, G, shapes, by_likelihood=range(len(shapes)))
            rho_f = shapes[shape]
            if a > 0:
                chain = a / (a + b)
                integrated = shape == 1
                part_f = a * (Hinv @ (correlated_information(J, D, rho_f) / np.outer(dscale, dscale)) @ Hinv)
                part_w = b * Hinv
                cov = (part_f + part_w) / np.outer(dscale, dscale)
                # each part's variance estimate has its own degrees of freedom: the filtered noise's few, the
                # independent noise's n - p; a parameter's variance combines them (Welch-Satterthwaite)
                vf, vw = np.diag(part_f), np.diag(part_w)
                nu_f = effective_dof(J, mask, G, rho_f)
                nu = (vf + vw) ** 2 / np.maximum(vf ** 2 / nu_f + vw ** 2 / dof, 1e-300)
        if chain is None and ar_order > 0:
            Bs = correlated_information(J, D, rho) / np.outer(dscale, dscale)
            # E[SSR] = sigma^2 (m - tr(H R)) with H the hat matrix: the fit absorbs more of correlated noise
            dof_c = max(m - float(np.trace(Hinv @ Bs)), 1.0)
            sigma2_c = ssr / dof_c
            cov = Hinv @ Bs @ Hinv / np.outer(dscale, dscale) * sigma2_c
            nu = np.full(p_all, effective_dof(J, mask, G, rho))
        elif chain is None:
            cov = cov_white
            nu = np.full(p_all, float(dof))
    except np.linalg.LinAlgError:
        cond, cov = float("inf"), np.full((p_all, p_all), np.nan)
        cov_white, nu = cov, np.full(p_all, float(dof))
    with np.errstate(invalid="ignore", divide="ignore"):
        widen = np.sqrt(np.diag(cov)[:P] / np.diag(cov_white)[:P])
    if P and not np.any(widen >= 1.0):  # never narrower than for independent noise (spurious negative correlation)
        cov, widen, nu, chain, integrated = cov_white, np.ones(P), np.full(p_all, float(dof)), None, None
    nu = np.where(np.isfinite(nu), np.maximum(nu, 1.0), float(dof))
    quantiles = {v: student_t_quantile(0.975, v) for v in set(nu.tolist())}  # often one nu for all
    q95 = np.array([quantiles[v] for v in nu.tolist()])  # per unknown
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    noise = dict(ar_order=int(ar_order), lag1=float(rho[1]) if len(rho) > 1 else 0.0, chain_fraction=chain,
                 chain_integrated=integrated,
                 dof=float(np.min(nu[:P])) if P else float(dof),
                 interval_factor=float(np.nanmax(widen)) if P and np.any(np.isfinite(widen)) else 1.0)
    names = [p.name for p in spec.params]
    with np.errstate(invalid="ignore", divide="ignore"):
        corr_u = cov / np.outer(sd, sd)
    params, ci, std = {}, {}, {}
    for i, p in enumerate(spec.params):
        val = float(p.decode(u[i]))
        params[p.name] = val
        # within the bounds: the fit's parameter space ends there (a log interval of a parameter with a relative sd
        # of 60 reached 4e-44 N/m below 1e5)
        ci[p.name] = (max(float(p.decode(u[i] - q95[i] * sd[i])), float(p.low)),
                      min(float(p.decode(u[i] + q95[i] * sd[i])), float(p.high)))
        deriv = val if p.transform == "log" else val * (1 - val / 0.5)
        std[p.name] = float(abs(deriv) * sd[i])
    corr = {a: {b: float(corr_u[i, j]) for j, b in enumerate(names)} for i, a in enumerate(names)}
    Dt = spec.n_time
    t_imp = [float(t_start[d] + u[P + d]) for d in range(D)]
    t_ci = [(t_imp[d] - q95[P + d] * sd[P + d], t_imp[d] + q95[P + d] * sd[P + d]) for d in range(D)]
    offset = [float(u[P + Dt + d]) for d in range(D)]
    offset_std = [float(sd[P + Dt + d]) for d in range(D)]
    mean = np.sum(data * mask) / m
    sst = float(np.sum(((data - mean) * mask) ** 2))
    ssr_plain = float(r_plain @ r_plain)
    r2 = 1.0 - ssr_plain / sst if sst > 0 else float("nan")
    rms = math.sqrt(ssr_plain / m)
    message = STOP_REASONS[code]
    # identifiability and quality
    if cond > 1e12:
        warnings.append(f"the Jacobian is near-singular (condition number {cond:.2g} of the scaled J^T J): "
                        "some parameters are not identifiable from this record")
    for i in range(P):
        for j in range(i + 1, P):
            c = corr_u[i, j]
            if np.isfinite(c) and abs(c) > 0.95:
                warnings.append(f"{names[i]} and {names[j]} are strongly correlated (r = {c:+.3f}): "
                                "not separately identifiable from this record")
    # 95 % of chi-square(1) as a cost difference, scaled as the parameter's variance for correlated residuals
    threshold = 0.5 * q95[:P] ** 2 * sigma2 * np.where(np.isfinite(widen), np.maximum(widen, 1.0), 1.0) ** 2
    edge = out.get("edge_costs")
    for i, p in enumerate(spec.params):
        if edge is not None and np.isfinite(out["cost"]):
            for side, (j, bound) in enumerate(((0, p.low), (1, p.high))):
                if edge[j, i] - out["cost"] < threshold[i]:
                    lo_, hi_ = ci[p.name]
                    ci[p.name] = (bound, hi_) if j == 0 else (lo_, bound)
                    word = "below" if j == 0 else "above"
                    warnings.append(f"{p.name} is not identifiable {word} the estimate: the record fits as well with "
                                    f"{p.name} = {bound:g} (the bound); its interval extends to the bound")
        if sd[i] > 0.25:
            warnings.append(f"{p.name} is poorly determined (relative sd {sd[i]:.0%}); its interval is approximate")
        if abs(u[i] - p.encode(p.low)) < 1e-6 or abs(u[i] - p.encode(p.high)) < 1e-6:
            warnings.append(f"{p.name} ended at a bound ({params[p.name]:g}); the interval is not reliable")
    if not converged:
        warnings.append(f"the fit did not converge ({message}); do not use its numbers")
    for d in range(Dt):  # the impact time's lower bound is the segment's first sample
        if converged and u[P + d] < 0.01 * spec.T:
            warnings.append(f"the impact time ended at the first sample of the record segment (t = {t_imp[d]:g} s): "
                            "the impact probably precedes the record, which then starts inside the pulse and biases "
                            "the moduli; the fit failed: use a record with samples before the impact")
            converged = False
            message = "the impact time ended at the record segment's first sample (the impact precedes the record)"
    if not np.isfinite(out["cost"]):
        converged = False
    if _explains_none(r2):  # worse than the record's mean: converged or not, far from any fit (a random sweep
        # found lumped starts and band limits above fs/2 ending here; a record of noise alone)
        warnings.append(f"the fitted model explains none of the record (R^2 = {r2:.3g}): the fit failed; do not use its numbers")
        if converged:
            message = f"the fitted model explains none of the record (R^2 = {r2:.3g})"
        converged = False
    if converged and np.isfinite(r2) and r2 < 0.9:
        warnings.append(f"poor fit (R^2 = {r2:.3f}): the model or the channel/filter settings may not match the record")
    ccodes = out["chain_codes"]
    ccost = out["chain_costs"]
    ok_chains = [i for i in range(len(ccodes)) if ccodes[i] in _CONVERGED_CODES]
    if converged and len(ok_chains) > 1:
        best = float(out["cost"])
        others = [i for i in ok_chains if ccost[i] > best * (1 + 1e-6)]
        if others:
            du = np.max(np.abs(out["chain_u"][others][:, :P] - u[:P]), axis=1)
            if np.any((ccost[others] < best * 1.05) & (du > 0.1)):
                warnings.append("another local minimum with nearly the same cost exists: the solution may not be unique")
    # a resolution check at the estimate (the fit steps at T / q)
    est_soil, est_dev = _models(spec, u[:P], soil, device)
    try:
        est_soil = jax.tree.map(float, est_soil)
        est_dev = jax.tree.map(float, est_dev)
        check_resolution(assemble(est_dev, est_soil.coefficients(est_dev.plate_radius)), spec.options())
    except ParameterError as e:
        warnings.append(f"the fit's time step is too coarse for the fitted soil ({e.message}); lower dt_max (fit.dt_max in the scenario)")
    co = est_soil.coefficients(est_dev.plate_radius)
    if _unresolved_nearfield(co, spec.step):
        warnings.append(f"stiff near field (K_p = {float(co.K_p) / float(co.K_l):.0f} x the cone's K): the samples right "
                        f"after each switch need a finer step; refit with dt_max <= {STIFF_DT:g} s (fit.dt_max in the scenario)")
    evaluation = None
    if converged:  # the dof of the figures' t: the smallest of the parameters' (as the summary's)
        t_eval = student_t_quantile(0.975, float(np.min(nu[:P]))) if P else 0.0
        evaluation = (spec.params, np.array(u[:P]), np.array(cov[:P, :P]), t_eval, soil, device)
    fitted = data + r_plain.reshape(D, -1)
    times = np.array([t_start[d] + np.arange(spec.n) * spec.T for d in range(D)])
    return FitResult(
        record=rec.name, channel=channel, parameters=params, ci95=ci, std=std, correlation=corr,
        rms_residual=rms, r_squared=r2, impact_time_s=t_imp, impact_time_ci95=t_ci, offset=offset, offset_std=offset_std,
        converged=bool(converged), iterations=int(out["iterations"]), message=message, warnings=warnings,
        n_samples=m, noise_std=math.sqrt(sigma2), soil=est_soil, device=est_dev, time=times,
        measured=np.where(mask, data, np.nan), fitted=np.where(mask, fitted, np.nan), mask=mask,
        chains=dict(costs=ccost, codes=ccodes, start_costs=out["start_costs"]), band=band, band_order=spec.band_order,
        force=force if spec.driven else None, load_threshold=load if spec.driven else None, residual_noise=noise,
        step_s=float(spec.step), evaluation_inputs=evaluation,
    )
