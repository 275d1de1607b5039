"""Parametric study: the effect of the unloading/loading ratio E_dyn_u / E_dyn_l over the 3 + 3 drop sequence.

lf.run with drops = 6 (the soil's plastic offset carries from drop to drop), vmapped over the ratio. The
device evaluates Evd from the mean s_max of drops 4-6; the pre-load drops 1-3 settle the soil.

What it shows: in this model every drop starts at rest with zero soil force and reloads on the loading
branch (eq 7 at the rest position keeps the offset), so s_max, and with it Evd, is the same for every drop
and every ratio (to round-off, ~1e-13 relative); E_dyn_u only sets the permanent set that accumulates
from drop to drop (middle panel).

Run from the repository root:  python examples/study_sawtooth_sequence.py
(writes examples/figures/sawtooth_sequence.png)
"""
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import lfwd_jax as lf
from lfwd_jax.plotting import plt, save

FIGURES = Path(__file__).resolve().parent / "figures"
FIGURES.mkdir(exist_ok=True)
OPT = lf.Options(dt=1e-4, duration=0.04, drops=6)
DEV = lf.STANDARD_DEVICE
E_L = 8e7
ratios = np.array([1.0, 1.25, 1.5, 2.0, 3.0, 4.0])


def sequence(ratio):
    soil = lf.SawToothNearField(E_dyn_l=E_L, E_dyn_u=ratio * E_L, K_p=8e7)
    return lf.run(DEV, soil, OPT, keep=("zp",))[1]


ev = {k: np.asarray(v) for k, v in jax.jit(jax.vmap(sequence))(jnp.asarray(ratios)).items()}
drops = np.arange(1, 7)
fig, ax = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
for i, r in enumerate(ratios):
    ax[0].plot(drops, ev["s_max_mm"][i], "o-", label=f"E_u/E_l = {r:g}")
    ax[1].plot(drops, np.cumsum(ev["permanent_set_mm"][i]), "o-")
test_evd = 22.5 / ev["s_max_mm"][:, 3:6].mean(axis=1) * (DEV.plate_radius / 0.15)
ax[2].plot(ratios, test_evd, "o-", label="Evd (mean s_max of drops 4-6)")
ax[2].plot(ratios, ev["Evd_MN_m2"][:, 0], "s--", label="Evd of drop 1")
ax[0].set_xlabel("drop")
ax[0].set_ylabel("s_max [mm]")
ax[0].legend(fontsize=8)
ax[1].set_xlabel("drop")
ax[1].set_ylabel("accumulated permanent set [mm]")
ax[2].set_xlabel("E_dyn_u / E_dyn_l")
ax[2].set_ylabel("Evd [MN/m2]")
ax[2].legend()
for a in ax:
    a.grid(alpha=0.3)
    a.ticklabel_format(axis="y", useOffset=False)
s_all = ev["s_max_mm"]
ax[0].set_ylim(0.95 * s_all.min(), 1.05 * s_all.max())
ax[2].set_ylim(0.95 * min(test_evd.min(), ev["Evd_MN_m2"].min()), 1.05 * max(test_evd.max(), ev["Evd_MN_m2"].max()))
save(fig, FIGURES / "sawtooth_sequence.png")
for r, e, zs in zip(ratios, test_evd, ev["permanent_set_mm"].sum(axis=1)):
    print(f"E_u/E_l = {r:4g}: test Evd = {e:6.2f} MN/m2, permanent set after 6 drops {zs:.3f} mm")
print("wrote", FIGURES / "sawtooth_sequence.png")
