"""Matplotlib figures (Agg backend, so they work without a screen)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pathlib import Path  # noqa: E402

from ._io import write_atomic  # noqa: E402


def figure_writer(fig, path):
    """fn(tmp_path) that saves ``fig`` in the format of the final ``path`` (png, pdf, svg)."""
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    return lambda tmp: fig.savefig(tmp, dpi=130, bbox_inches="tight", format=fmt)


def save(fig, path) -> None:
    """Save a figure atomically (format from the file name)."""
    write_atomic(path, figure_writer(fig, path))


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
    for a in ax.flat:
        a.grid(alpha=0.3)
    fig.tight_layout()
    if path is not None:
        save(fig, path)
    return fig
