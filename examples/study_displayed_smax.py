"""Parametric study: the settlement amplitude a device displays (band-limited acceleration integrated twice)
against the plate's true s_max, over the soil modulus and the corners of the measuring chain.

The paper's device section gives the measuring chain's frequency range as 8 - 100 Hz. The chain here is
lfwd_jax.BandLimit (Butterworth high-pass at low_hz and low-pass at high_hz, order 2 each) followed by
lfwd_jax.displayed_settlement (integrate, high-pass the velocity again, integrate). Soils: saw-tooth cone
with near field, E_dyn_u = 2 E_dyn_l, K_p = 1 m x E_dyn_l; one drop of the standard device, 60 ms record,
dt = 10 us (fs = 100 kHz). All soils run in one jax.vmap over lf.run.

Run from the repository root:  python examples/study_displayed_smax.py
Writes examples/figures/study_displayed_smax.png and prints the table behind it.
"""
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.ticker
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import lfwd_jax as lf  # noqa: E402

FIGURES = Path(__file__).resolve().parent / "figures"
FIGURES.mkdir(exist_ok=True)

OPTS = lf.Options(dt=1e-5, duration=0.06, catch=True)
FS = 1.0 / OPTS.dt
E_L = jnp.geomspace(2e7, 4e8, 16)  # Pa, loading constrained modulus
LOWS = (None, 1.0, 2.0, 4.0, 8.0, 16.0)  # Hz, high-pass corners (None: no high-pass)
HIGH = 100.0  # Hz


def record(E_dyn_l):
    soil = lf.SawToothNearField(E_dyn_l=E_dyn_l, E_dyn_u=2.0 * E_dyn_l, K_p=1.0 * E_dyn_l)
    series, ev = lf.run(lf.STANDARD_DEVICE, soil, OPTS, keep=("zp", "ap"))
    return series["zp"][0], series["ap"][0], ev["s_max_mm"][0] * 1e-3, ev["Evd_MN_m2"][0]


zp, ap, s_true, evd_true = jax.vmap(record)(E_L)  # (16, n) histories, (16,) true s_max [m] and Evd
ratios = {}
for low in LOWS:
    band = lf.BandLimit(low, HIGH, 2)
    ratios[low] = np.asarray(lf.displayed_s_max(ap, FS, band) / s_true)  # the chain runs batched on the last axis
ratio_acc_only = np.asarray(lf.displayed_s_max(ap, FS, lf.BandLimit(), highpass_velocity=False) / s_true)
ratio_open = np.asarray(lf.displayed_s_max(ap, FS, lf.BandLimit(None, None)) / s_true)

print("E_dyn_l [MPa]  true Evd [MN/m2]  true s_max [mm]  displayed/true: " + "  ".join(
    f"{'none' if lo is None else f'{lo:g} Hz':>7}" for lo in LOWS) + "  8Hz acc-only   open")
for i in range(len(E_L)):
    print(f"{float(E_L[i]) / 1e6:13.1f}  {float(evd_true[i]):16.2f}  {float(s_true[i]) * 1e3:15.4f}  " + "  ".join(
        f"{ratios[lo][i]:7.3f}" for lo in LOWS) + f"  {ratio_acc_only[i]:12.3f}  {ratio_open[i]:5.3f}")

fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
for low in LOWS:
    label = f"high-pass {low:g} Hz" if low is not None else "no high-pass"
    lw = 2.5 if low == 8.0 else 1.2
    ax1.plot(np.asarray(evd_true), ratios[low], marker="o", ms=3, lw=lw, label=f"{label}, low-pass {HIGH:g} Hz")
ax1.plot(np.asarray(evd_true), ratio_acc_only, "k--", lw=1, label="8-100 Hz, no velocity high-pass")
ax1.set_xscale("log")
ax1.set_xticks([10, 20, 50, 100, 200])
ax1.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
ax1.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
ax1.set_xlabel("true Evd [MN/m$^2$] (from the plate's true s_max)")
ax1.set_ylabel("displayed s_max / true s_max [-]")
ax1.set_title("Settlement amplitude shown by a band-limited chain (order 2)")
ax1.grid(True, which="both", alpha=0.3)
ax1.legend(fontsize=7)

i = int(np.argmin(np.abs(np.asarray(E_L) - 8e7)))
t_ms = np.arange(zp.shape[1]) * OPTS.dt * 1e3
ax2.plot(t_ms, np.asarray(zp[i]) * 1e3, "k", lw=2, label="true plate displacement")
for low in (1.0, 8.0):
    s = lf.displayed_settlement(ap[i], FS, lf.BandLimit(low, HIGH, 2))
    ax2.plot(t_ms, np.asarray(s) * 1e3, label=f"displayed, {low:g}-{HIGH:g} Hz")
ax2.set_xlabel("time after impact [ms]")
ax2.set_ylabel("settlement [mm]")
ax2.set_title(f"E_dyn_l = {float(E_L[i]) / 1e6:.0f} MPa (true Evd {float(evd_true[i]):.1f} MN/m$^2$)")
ax2.grid(True, alpha=0.3)
ax2.legend(fontsize=8)
fig.tight_layout()
out = FIGURES / "study_displayed_smax.png"
fig.savefig(out, dpi=120)
print(f"wrote {out}")
