"""jax.vmap of the pure ``lf.run`` over batched soil and device leaves equals a Python loop over the batch."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import lfwd_jax as lf
from conftest import E_U, OPT

KEEP = ("zp", "vp", "ap")


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float64) for x in xs]), *trees)


def _assert_batch_equals_loop(batched, looped, tol=1e-12, tol_quiet=1e-10):
    """Series to ``tol`` of their peak while the plate moves; evaluation to ``tol`` relative.

    Once the plate's velocity has decayed below 1e-9 of its peak (for good), the saw-tooth reversals are zero
    crossings of a velocity at round-off level: batched and unbatched code differ in the last bits and may
    place such a reversal one step apart (seen: |vp| ~ 4e-13 m/s at t = 56.7 ms). That changes the series by
    ~1e-12 of the peak, so the quiet tail is held to ``tol_quiet``.
    """
    series_b, eval_b = batched
    for i, (series_i, eval_i) in enumerate(looped):
        vp = np.abs(np.asarray(series_i["vp"]))[0]
        loud = np.flatnonzero(vp >= 1e-9 * vp.max())
        quiet_from = loud[-1] + 1
        for key in KEEP:
            a, b = np.asarray(series_b[key][i])[0], np.asarray(series_i[key])[0]
            assert a.shape == b.shape
            scale = np.max(np.abs(b))
            d = np.abs(a - b)
            assert np.max(d[:quiet_from]) <= tol * scale, f"member {i}, series {key}: {np.max(d[:quiet_from]) / scale:.2e}"
            if quiet_from < d.size:
                assert np.max(d[quiet_from:]) <= tol_quiet * scale, f"member {i}, series {key} (quiet tail)"
        for key, v in eval_i.items():
            a, b = np.asarray(eval_b[key][i]), np.asarray(v)
            np.testing.assert_allclose(a, b, rtol=tol, atol=0, err_msg=f"member {i}, evaluation {key}")


def test_vmap_over_soils_equals_loop():
    dev = lf.Device()
    soils = [
        lf.SawToothNearField(E_dyn_l=E, E_dyn_u=E_U, K_p=Kp, poisson=nu)
        for E, Kp, nu in ((5e7, 6e7, 0.25), (8e7, 8e7, 0.3), (1.2e8, 2e8, 0.35), (1.6e8, 1e8, 0.4))
    ]
    for s in soils:
        lf.check_inputs(dev, s, OPT)
    batched = jax.vmap(lambda soil: lf.run(dev, soil, OPT, keep=KEEP))(_stack(soils))
    looped = [lf.run(dev, s, OPT, keep=KEEP) for s in soils]
    # the batch members differ (the comparison is not vacuous)
    s_max = np.asarray(batched[1]["s_max_mm"][:, 0])
    assert np.all(np.diff(s_max) != 0)
    _assert_batch_equals_loop(batched, looped)


def test_vmap_over_devices_equals_loop():
    soil = lf.SawTooth(E_dyn_l=8e7, E_dyn_u=E_U)
    devices = [
        lf.Device(drop_height=h, buffer_damping=c, drop_mass=m)
        for h, c, m in ((0.72, 103.0, 10.0), (0.5, 150.0, 10.0), (0.3, 80.0, 12.0))
    ]
    for d in devices:
        lf.check_inputs(d, soil, OPT)
    batched = jax.vmap(lambda dev: lf.run(dev, soil, OPT, keep=KEEP))(_stack(devices))
    looped = [lf.run(d, soil, OPT, keep=KEEP) for d in devices]
    _assert_batch_equals_loop(batched, looped)


def test_run_takes_keep_as_a_list_or_one_name_and_names_an_unknown_series():
    """``keep`` is a static argument of the jitted program: a list (unhashable) or a single name is converted
    before the call, so ``lf.run(..., keep=["zp"])`` returns what the tuple does; an unknown name is an error
    that names ``keep`` and the allowed series."""
    device, soil = lf.Device(), lf.Cone(E_dyn=8e7)
    ref, ev_ref = lf.run(device, soil, OPT, keep=("zp", "Fb"))
    for keep in (["zp", "Fb"], "zp"):
        series, ev = lf.run(device, soil, OPT, keep=keep)
        assert sorted(series) == sorted([keep] if isinstance(keep, str) else keep)
        for k, v in series.items():
            np.testing.assert_array_equal(np.asarray(v), np.asarray(ref[k]))
        np.testing.assert_array_equal(np.asarray(ev["s_max_mm"]), np.asarray(ev_ref["s_max_mm"]))
    for bad, what in ((["zp", "zz"], "unknown series 'zz'"), (3, "expected series names")):
        try:
            lf.run(device, soil, OPT, keep=bad)
        except lf.ParameterError as err:
            assert err.field == "keep" and what in str(err) and "zp_event" in str(err)
        else:
            raise AssertionError(f"keep={bad!r} accepted")
