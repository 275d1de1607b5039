"""Parametric study: the effect of eps_k = K_p / K, the near-field spring against the cone's static stiffness.

K = soil.cone_stiffness(E_dyn, nu, r) (eq 1). As eps_k grows the near field stiffens and the model tends to
the cone without near field (model notes item 6, restated in docs/departures.md); the dashed line is that limit (lf.Cone).

Run from the repository root:  python examples/study_eps_k.py   (writes examples/figures/eps_k.png)
"""
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import lfwd_jax as lf
from lfwd_jax.plotting import plt, save
from lfwd_jax.soil import cone_stiffness

FIGURES = Path(__file__).resolve().parent / "figures"
FIGURES.mkdir(exist_ok=True)
OPT = lf.Options(dt=1e-4, duration=0.04)
DEV = lf.STANDARD_DEVICE
eps = np.geomspace(0.1, 100.0, 40)

fig, ax = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
for E in (5e7, 1e8, 2e8):
    K = float(cone_stiffness(E, 0.3, DEV.plate_radius))
    f = jax.jit(jax.vmap(lambda kp, E=E: lf.run_reduced(DEV, lf.NearField(E_dyn=E, K_p=kp), OPT)))
    ev = {k: np.asarray(v[:, 0]) for k, v in f(jnp.asarray(eps * K)).items()}
    cone = lf.run_reduced(DEV, lf.Cone(E_dyn=E), OPT)
    line, = ax[0].semilogx(eps, ev["Evd_MN_m2"], label=f"E_dyn = {E / 1e6:g} MN/m2")
    ax[0].axhline(float(cone["Evd_MN_m2"][0]), ls="--", color=line.get_color(), lw=0.8)
    ax[1].semilogx(eps, ev["s_over_v_ms"], color=line.get_color())
    print(f"E_dyn = {E / 1e6:g} MN/m2: Evd {ev['Evd_MN_m2'][0]:.2f} (eps_k = 0.1) -> {ev['Evd_MN_m2'][-1]:.2f} "
          f"(eps_k = 100); cone limit {float(cone['Evd_MN_m2'][0]):.2f}")
ax[0].set_xlabel("eps_k = K_p / K")
ax[0].set_ylabel("Evd [MN/m2]")
ax[0].legend()
ax[1].set_xlabel("eps_k = K_p / K")
ax[1].set_ylabel("s/v [ms]")
for a in ax:
    a.grid(True, which="both", alpha=0.3)
save(fig, FIGURES / "eps_k.png")
print("wrote", FIGURES / "eps_k.png")
