"""Parametric study: the effect of the buffer precompression z_0pre and of the drop height h0.

Saw-tooth soil with near field (E_dyn_l = 80, E_dyn_u = 160 MN/m2, K_p = 80 MN/m ...), one drop, vmapped with
lf.run_reduced. Precompression raises the force at first touch (k z_0pre + c v1, model notes item 4, restated in docs/departures.md) and
lets the stop end the contact (eq 17); a higher drop raises the impact velocity sqrt(2 g h0).

Run from the repository root:  python examples/study_precompression_drop_height.py
(writes examples/figures/precompression_drop_height.png)
"""
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import lfwd_jax as lf
from lfwd_jax.plotting import plt, save

FIGURES = Path(__file__).resolve().parent / "figures"
FIGURES.mkdir(exist_ok=True)
OPT = lf.Options(dt=1e-4, duration=0.04)
SOIL = lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7)
DEV = lf.STANDARD_DEVICE


def figures(field, values):
    f = jax.jit(jax.vmap(lambda v: lf.run_reduced(dataclasses.replace(DEV, **{field: v}), SOIL, OPT)))
    return {k: np.asarray(v[:, 0]) for k, v in f(jnp.asarray(values)).items()}


pre = np.linspace(0.0, 0.01, 41)
h0 = np.linspace(0.3, 1.0, 36)
a = figures("buffer_precompression", pre)
b = figures("drop_height", h0)
fig, ax = plt.subplots(2, 2, figsize=(10, 7), constrained_layout=True)
ax[0, 0].plot(pre * 1e3, a["Evd_MN_m2"])
ax[0, 0].set_ylabel("Evd [MN/m2]")
ax[1, 0].plot(pre * 1e3, a["buffer_force_max_N"] / 1e3, label="peak buffer force")
ax[1, 0].plot(pre * 1e3, a["contact_duration_s"] * 1e3, label="contact duration [ms]")
ax[1, 0].set_xlabel("buffer precompression z_0pre [mm]")
ax[1, 0].set_ylabel("kN / ms")
ax[1, 0].legend()
ax[0, 1].plot(h0, b["Evd_MN_m2"])
ax[1, 1].plot(h0, b["buffer_force_max_N"] / 1e3, label="peak buffer force")
ax[1, 1].plot(h0, b["s_max_mm"] * 10, label="s_max [0.1 mm]")
ax[1, 1].set_xlabel("drop height h0 [m]")
ax[1, 1].legend()
for x in ax.flat:
    x.grid(alpha=0.3)
fig.suptitle("Evd, peak force and contact duration against precompression and drop height")
save(fig, FIGURES / "precompression_drop_height.png")
print(f"precompression 0 -> 10 mm: Evd {a['Evd_MN_m2'][0]:.2f} -> {a['Evd_MN_m2'][-1]:.2f} MN/m2, "
      f"Fb_max {a['buffer_force_max_N'][0]:.0f} -> {a['buffer_force_max_N'][-1]:.0f} N")
print(f"drop height 0.3 -> 1.0 m: Evd {b['Evd_MN_m2'][0]:.2f} -> {b['Evd_MN_m2'][-1]:.2f} MN/m2")
print("wrote", FIGURES / "precompression_drop_height.png")
