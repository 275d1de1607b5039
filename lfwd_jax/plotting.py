"""Matplotlib figures.

The backend is left to matplotlib (inline in a notebook, Agg without a screen): importing this module does
not change it, so a notebook keeps showing its figures. The ``lfwd`` command selects Agg itself.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from ._io import write_atomic


def figure_writer(fig, path):
    """fn(tmp_path) that saves ``fig`` in the format of the final ``path`` (png, pdf, svg)."""
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    return lambda tmp: fig.savefig(tmp, dpi=130, bbox_inches="tight", format=fmt)


def save(fig, path) -> None:
    """Save a figure atomically (format from the file name)."""
    write_atomic(path, figure_writer(fig, path))


def _finish(fig, ax, path):
    """Grid on every panel, tight layout, save to ``path`` if given; returns the figure."""
    for a in ax.flat:
        a.grid(alpha=0.3)
    fig.tight_layout()
    if path is not None:
        save(fig, path)
    return fig


def plot_result(result, path=None, drop: int = 0):
    """Four panels for one drop: plate displacement, plate acceleration, forces, force-displacement loop."""
    s = {k: v[drop] for k, v in result.series.items()}
    t = result.time * 1e3
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5))
    ax[0, 0].plot(t, s["zp"] * 1e3, label="plate z")
    ax[0, 0].plot(t, s["zpl"] * 1e3, "--", lw=1, label="plastic offset")
    ax[0, 0].set(xlabel="time since impact [ms]", ylabel="displacement [mm] (down +)", title="Plate settlement")
    ax[0, 0].legend()
    ax[0, 1].plot(t, s["ap"], color="C1")
    ax[0, 1].set(xlabel="time since impact [ms]", ylabel="acceleration [m/s²] (down +)", title="Plate acceleration")
    ax[1, 0].plot(t, s["Fb"] / 1e3, label="buffer force")
    ax[1, 0].plot(t, s["Fs"] / 1e3, label="soil force")
    ax[1, 0].set(xlabel="time since impact [ms]", ylabel="force [kN]", title="Forces")
    ax[1, 0].legend()
    ax[1, 1].plot(s["zp"] * 1e3, s["Fs"] / 1e3, color="C2")
    ax[1, 1].set(xlabel="plate displacement [mm]", ylabel="soil force [kN]", title="Soil force-displacement loop")
    e = result.drop(drop)
    fig.suptitle(
        f"{result.soil.name}, drop {drop + 1}: s_max = {e['s_max_mm']:.3f} mm, Evd = {e['Evd_MN_m2']:.1f} MN/m², "
        f"s/v = {e['s_over_v_ms']:.2f} ms"
    )
    return _finish(fig, ax, path)


def plot_fit(res, path=None, drop: int = 0):
    """Four panels of a fit: measured vs fitted signal, residuals, plate displacement, soil force loop."""
    from .api import run
    from .units import axis_label
    from .solver import Options

    t = res.time[drop]
    m = res.mask[drop]
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5))
    unit = res.unit
    ax[0, 0].plot(t[m] * 1e3, res.measured[drop][m], ".", ms=2.5, color="0.45", label="measured")
    ax[0, 0].plot(t[m] * 1e3, res.fitted[drop][m], color="C3", lw=1.4, label="fitted model")
    ax[0, 0].axvline(res.impact_time_s[drop] * 1e3, color="C0", ls=":", lw=1, label="fitted impact time")
    ax[0, 0].set(xlabel="record time [ms]", ylabel=axis_label(res.channel),
                 title="Measured and fitted (down +)")
    ax[0, 0].legend()
    resid = res.measured[drop][m] - res.fitted[drop][m]
    ax[0, 1].plot(t[m] * 1e3, resid, ".", ms=2.5, color="C1")
    ax[0, 1].axhline(0, color="k", lw=0.8)
    for k in (-2, 2):
        ax[0, 1].axhline(k * res.noise_std, color="k", lw=0.6, ls="--")
    ax[0, 1].set(xlabel="record time [ms]", ylabel=f"residual [{unit}]",
                 title=f"Residuals (RMS {res.rms_residual:.3g} {unit}, R² = {res.r_squared:.4f}; ±2σ dashed)")
    if res.force is not None:  # load-driven: the record's force drives the fitted soil
        from .driven import simulate_driven

        F, fs = res.force[drop][m], 1.0 / float(t[1] - t[0])
        onset = min(max(float(res.impact_time_s[drop] - t[m][0]), 0.0), (F.size - 2.5) / fs)  # as it was fitted
        level = 0.0 if res.load_threshold is None else float(res.load_threshold[drop])
        out = simulate_driven(res.soil, F, fs, res.device, onset=onset, interpolation="cubic", load_threshold=level)
        ts, zp, Fs = t[m], np.asarray(out["zp"]), np.asarray(out["Fs"])
    else:
        duration = max(float(t[m][-1] - res.impact_time_s[drop]), 0.01)
        series, _ = run(res.device, res.soil, Options(dt=1e-5, duration=duration), keep=("zp", "Fs"))
        ts = res.impact_time_s[drop] + np.arange(series["zp"].shape[-1]) * 1e-5
        zp, Fs = np.asarray(series["zp"][0]), np.asarray(series["Fs"][0])
    ax[1, 0].plot(ts * 1e3, zp * 1e3, color="C2")
    ax[1, 0].set(xlabel="record time [ms]", ylabel="plate displacement [mm] (down +)",
                 title="Plate displacement of the fitted model")
    ax[1, 1].plot(zp * 1e3, Fs / 1e3, color="C4")
    ax[1, 1].set(xlabel="plate displacement [mm]", ylabel="soil force [kN]", title="Soil force-displacement loop (fitted)")
    from .inverse import display_unit

    est = ", ".join(f"{k} = {v * display_unit(k)[1]:.4g} {display_unit(k)[0]}".rstrip() for k, v in res.parameters.items())
    status = "" if res.converged else "  [NOT CONVERGED]"
    fig.suptitle(f"{res.record}: {est}{status}")
    return _finish(fig, ax, path)
