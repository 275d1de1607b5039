"""Agreement with the independent event-located reference solver (tests/reference.py: scipy expm + brentq),
and convergence with the step size dt.

Accuracy targets at the default dt = 1e-5 s (docs/accuracy.md):
  |s_max err| <= 1e-4 relative, |Fb_max err| <= 1e-4 relative, contact duration <= 1e-4 relative,
  RMS(ap - ap_ref) / max|ap_ref| <= 1e-3 (RMS(Fb - Fb_ref) / max|Fb_ref| on rigid ground, where ap = 0).
"""
from __future__ import annotations

import numpy as np
import pytest

import lfwd_jax as lf
from conftest import (
    E_L, E_U, EVENT_CODE, K_P, OPT, events_of, ref_params, reference, rel, rel_rms, simulate, standard_soils,
)
from reference import reference_solution

TARGET = dict(s_max=1e-4, Fb_max=1e-4, contact=1e-4, ap_rms=1e-3, zpl_end=1e-4)


def compare(soil, device, options, stride=1):
    """Errors of the simulator against the reference: a dict of relative errors and both event lists."""
    res = simulate(soil, device, options)
    ref = reference(soil, device, options, stride=stride)
    ev = res.evaluation
    S = {k: v[0, ::stride] for k, v in res.series.items()}
    out = dict(
        Fb_max=rel(ev["buffer_force_max_N"][0], ref["Fb_max"]),
        contact=rel(ev["contact_duration_s"][0], ref["t_first_uplift"]),
        Fb_rms=rel_rms(S["Fb"], ref["Fb"]),
        z0_rms=rel_rms(S["z0"], ref["z0"]),
    )
    if ref["s_max"] > 0:
        out.update(
            s_max=rel(ev["s_max_mm"][0] * 1e-3, ref["s_max"]),
            ap_rms=rel_rms(S["ap"], ref["ap"]),
            zp_rms=rel_rms(S["zp"], ref["zp"]),
        )
    zpl_end = res.series["zpl"][0, -1]
    out["zpl_end_abs"] = abs(zpl_end - ref["zpl_end"])
    out["zpl_end"] = out["zpl_end_abs"] / abs(ref["zpl_end"]) if ref["zpl_end"] != 0 else out["zpl_end_abs"]
    out["permanent_set_abs"] = abs(ev["permanent_set_mm"][0] * 1e-3 - ref["zpl_end"])
    out["events"] = events_of(res.series["event"][0], options.dt)
    out["ref_events"] = [(t, EVENT_CODE[k]) for t, k in ref["events"]]
    out["n_uplifts"] = int(ev["n_uplifts"][0])
    return out


def assert_events_match(pkg, ref, dt, n_first):
    """The first ``n_first`` events agree in kind and order; each reference event time lies in the step the
    simulator reports it at (or the step before, when two events share a step)."""
    n = min(n_first, len(ref))
    assert len(pkg) >= n, f"simulator reports {len(pkg)} events, reference {len(ref)}: {pkg[:n]} vs {ref[:n]}"
    for i in range(n):
        (tp, cp), (tr, cr) = pkg[i], ref[i]
        assert cp == cr, f"event {i}: simulator code {cp} at {tp:.6f} s, reference code {cr} at {tr:.9f} s"
        assert tp - 2 * dt - 1e-12 <= tr <= tp + 1e-12, f"event {i} (code {cp}): sample {tp:.6f} s, reference {tr:.9f} s"


def assert_targets(err, what=("s_max", "Fb_max", "contact", "ap_rms", "zpl_end"), factor=1.0):
    for key in what:
        if key not in err:
            continue
        assert err[key] <= factor * TARGET[key], f"{key}: error {err[key]:.3e} > {factor * TARGET[key]:.1e}"


# ------------------------------------------------------------------------------------------------------
# 6. every model at the default dt


@pytest.mark.parametrize("name", list(standard_soils()))
def test_agreement_every_model(name, device):
    soil = standard_soils()[name]
    err = compare(soil, device, OPT)
    assert_targets(err)
    if name == "rigid":
        assert err["Fb_rms"] <= TARGET["ap_rms"]
    # permanent set (evaluation) = zpl_end of the reference, to 1e-4 of the set or 1e-12 m when there is none
    ref_set = reference(soil, device, OPT)["zpl_end"]
    assert err["permanent_set_abs"] <= 1e-4 * abs(ref_set) + 1e-12
    assert err["n_uplifts"] == sum(1 for _, c in err["ref_events"] if c in (1, 2))
    # events: the first few (large-amplitude) ones, and every uplift / re-contact
    assert_events_match(err["events"], err["ref_events"], OPT.dt, n_first=5)
    big = lambda ev: [e for e in ev if e[1] != 4]  # noqa: E731
    assert_events_match(big(err["events"]), big(err["ref_events"]), OPT.dt, n_first=10)
    assert len(big(err["events"])) == len(big(err["ref_events"]))


def test_agreement_precompressed_device():
    """z0pre = 2 mm: the force at touch is k z0pre + c v1 and the pulse ends at the stop (event 2)."""
    dev = lf.Device(buffer_precompression=2e-3)
    soil = lf.Cone(E_dyn=E_L)
    err = compare(soil, dev, OPT)
    assert_targets(err)
    assert [c for _, c in err["ref_events"] if c != 4] == [2]
    assert_events_match(err["events"], err["ref_events"], OPT.dt, n_first=5)
    assert [c for _, c in err["events"] if c != 4] == [2]


#: Bouncing: a low drop so that the weight comes back within the record; a lightly damped lumped soil so that
#: the plate still vibrates when the weight lands again (re-contact on a moving plate).
BOUNCE_DEVICE = lf.Device(drop_height=0.1)
BOUNCE_SOIL = lf.Lumped(K=2.0e7, C=2.0e3)
BOUNCE_OPT = lf.Options(dt=2e-5, duration=0.32)
BOUNCE_STRIDE = 4


def test_agreement_bouncing_with_recontact():
    err = compare(BOUNCE_SOIL, BOUNCE_DEVICE, BOUNCE_OPT, stride=BOUNCE_STRIDE)
    codes = [c for _, c in err["ref_events"] if c != 4]
    assert codes == [1, 3, 1], f"reference events {codes}: the scenario should bounce once"
    assert_targets(err, factor=4.0)  # dt = 2e-5: four times the default-dt targets
    assert err["z0_rms"] <= 1e-4
    pkg_big = [e for e in err["events"] if e[1] != 4]
    ref_big = [e for e in err["ref_events"] if e[1] != 4]
    assert_events_match(pkg_big, ref_big, BOUNCE_OPT.dt, n_first=3)
    assert len(pkg_big) == 3
    assert_events_match(err["events"], err["ref_events"], BOUNCE_OPT.dt, n_first=10)
    assert err["n_uplifts"] == 2


def test_agreement_second_impact_on_a_plate_at_rest():
    """A low drop on a saw-tooth soil with near field: the weight lands again about 0.18 s after its uplift,
    on a plate that has come to rest (node velocity at round-off level), and the landing loads the soil on
    its loading branch again. The rebound is nearly elastic (the flight matches an uplift velocity of
    0.88 m/s against an impact at 0.99 m/s), so the second impact adds nearly the first one's permanent set.
    (The reference solver kept the unloading branch through the second impact until it read the node's
    direction after a re-contact: then its set was 46 % low, tests/reference.py.)"""
    device = lf.Device(drop_height=0.05)
    soil = lf.SawToothNearField(E_dyn_l=3e7, E_dyn_u=4e7, K_p=1e8)
    opt = lf.Options(dt=2e-5, duration=0.3)
    err = compare(soil, device, opt, stride=5)
    big = lambda ev: [e for e in ev if e[1] != 4]  # noqa: E731
    assert [c for _, c in big(err["ref_events"])] == [1, 3, 1], "the scenario should land once more"
    assert_events_match(big(err["events"]), big(err["ref_events"]), opt.dt, n_first=3)
    assert err["n_uplifts"] == 2
    # the first impact's figures, and the set at the end of the record after both impacts
    assert_targets(err, what=("Fb_max", "contact", "zpl_end"), factor=2.0)
    assert err["permanent_set_abs"] <= 1e-4 * abs(reference(soil, device, opt, stride=5)["zpl_end"])
    first = simulate(soil, device, opt.replace(catch=True)).evaluation["permanent_set_mm"][0]
    both = simulate(soil, device, opt).evaluation["permanent_set_mm"][0]
    assert 1.7 < both / first < 2.0


@pytest.mark.parametrize("dt", [4e-5, 2e-5])
def test_recontact_on_a_plate_at_rest_is_not_delayed_by_round_off(dt):
    """A saw-tooth soil without near field, 5 cm drop: the weight lands again 0.18 s after its uplift on a plate
    at rest, whose node velocity flips sign at round-off (1e-18 m/s). At dt = 2e-5 s such a flip fell in the
    landing's step and was taken as a reversal first, the re-contact a step late: the permanent set was then
    2.5e-5 (relative) off the reference, 1.4e-6 at 4e-5 s. Flips below solver.REV_TOL are not reversals."""
    device = lf.Device(drop_height=0.05)
    soil = lf.SawTooth(E_dyn_l=8e7, E_dyn_u=1.6e8)
    opt = lf.Options(dt=dt, duration=0.3)
    ref = reference(soil, device, lf.Options(dt=2e-5, duration=0.3), stride=50)
    t_land = [t for t, k in ref["events"] if k == "recontact"]
    assert len(t_land) == 1
    res = simulate(soil, device, opt)
    ev = res.series["event"][0]
    landed = np.flatnonzero(ev == EVENT_CODE["recontact"]) * dt
    assert len(landed) == 1 and landed[0] - dt - 1e-12 <= t_land[0] <= landed[0] + 1e-12  # in its own step
    assert rel(res.evaluation["permanent_set_mm"][0] * 1e-3, ref["zpl_end"]) <= 1e-7


def test_agreement_catch():
    """catch=True: the operator catches the weight after its first rebound, so it never lands again."""
    opt = BOUNCE_OPT.replace(catch=True)
    err = compare(BOUNCE_SOIL, BOUNCE_DEVICE, opt, stride=BOUNCE_STRIDE)
    assert [c for _, c in err["ref_events"] if c != 4] == [1]
    assert_targets(err, factor=4.0)
    assert err["z0_rms"] <= 1e-4
    assert [c for _, c in err["events"] if c != 4] == [1]
    assert err["n_uplifts"] == 1
    assert_events_match(err["events"], err["ref_events"], opt.dt, n_first=10)
    # without catch the same run lands again
    free = simulate(BOUNCE_SOIL, BOUNCE_DEVICE, BOUNCE_OPT)
    assert np.any(free.series["event"][0] == 3)


# ------------------------------------------------------------------------------------------------------
# 5. convergence with dt

CONV_DTS = (4e-5, 2e-5, 1e-5, 5e-6)
CONV_SOIL = lf.SawToothNearField(E_dyn_l=E_L, E_dyn_u=E_U, K_p=K_P)


def _conv_options(dt):
    return OPT if dt == OPT.dt else OPT.replace(dt=dt)


def test_convergence_with_dt(capsys):
    """Errors against the reference for dt = 4e-5 ... 5e-6 s, waveforms compared at the common sample
    times (the dt = 4e-5 grid). The default dt meets the targets, and no error grows as dt decreases."""
    dev = lf.Device()
    coarse = _conv_options(CONV_DTS[0])
    ref = reference(CONV_SOIL, dev, coarse)
    rows = []
    for dt in CONV_DTS:
        opt = _conv_options(dt)
        res = simulate(CONV_SOIL, dev, opt)
        stride = int(round(CONV_DTS[0] / dt))
        S = {k: v[0, ::stride] for k, v in res.series.items()}
        assert S["ap"].size == ref["ap"].size
        ev = res.evaluation
        rows.append(dict(
            dt=dt,
            s_max=rel(ev["s_max_mm"][0] * 1e-3, ref["s_max"]),
            Fb_max=rel(ev["buffer_force_max_N"][0], ref["Fb_max"]),
            contact=rel(ev["contact_duration_s"][0], ref["t_first_uplift"]),
            ap_rms=rel_rms(S["ap"], ref["ap"]),
            zp_rms=rel_rms(S["zp"], ref["zp"]),
            zpl_end=rel(res.series["zpl"][0, -1], ref["zpl_end"]),
        ))
    cols = ("s_max", "Fb_max", "contact", "ap_rms", "zp_rms", "zpl_end")
    lines = [f"convergence, soil {CONV_SOIL.name} (E_l {E_L:g}, E_u {E_U:g}, K_p {K_P:g}), standard device, "
             "relative errors against tests/reference.py",
             f"{'dt [s]':>8} " + " ".join(f"{c:>10}" for c in cols)]
    lines += [f"{r['dt']:>8.1e} " + " ".join(f"{r[c]:>10.2e}" for c in cols) for r in rows]
    with capsys.disabled():
        print("\n" + "\n".join(lines))

    default = next(r for r in rows if r["dt"] == OPT.dt)
    assert_targets(default)
    # no error grows as dt decreases: a factor 1.5 for irregular event luck, plus a round-off floor
    floor = dict(s_max=1e-9, Fb_max=1e-9, contact=1e-9, ap_rms=1e-9)
    for a, b in zip(rows[:-1], rows[1:]):
        for key, fl in floor.items():
            assert b[key] <= 1.5 * a[key] + fl, f"{key} grows from {a[key]:.2e} (dt {a['dt']:g}) to {b[key]:.2e} (dt {b['dt']:g})"
    # and the waveform error really falls: at least 10x from the coarsest to the finest dt
    assert rows[-1]["ap_rms"] <= 0.1 * rows[0]["ap_rms"]


def test_propagator_roundoff_floor(device):
    """Between switches the propagators are exact (solver.py: "the solution is exact at any dt"), so with no
    switch before the peaks of a linear cone the errors of s_max and Fb_max are round-off. In float64 over the
    ~1000 steps to the peak that is ~1e-13 (the reference agrees to ~2e-13 with fewer squarings,
    Options(squarings=3)); 1e-11 leaves a factor 50. The accuracy targets (1e-4) are far looser: this checks
    the exactness claim, i.e. that the scaling-and-squaring of the propagators does not lose digits.
    """
    soil = lf.Cone(E_dyn=E_L)
    for opt in (OPT, OPT.replace(dt=5e-6)):
        res = simulate(soil, device, opt)
        ref = reference(soil, device, opt, stride=10)
        e_s = rel(res.evaluation["s_max_mm"][0] * 1e-3, ref["s_max"])
        e_F = rel(res.evaluation["buffer_force_max_N"][0], ref["Fb_max"])
        assert e_s <= 1e-11 and e_F <= 1e-11, f"dt {opt.dt:g}: s_max error {e_s:.2e}, Fb_max error {e_F:.2e}"


@pytest.mark.parametrize("name", list(standard_soils()))
def test_peak_soil_force_is_refined_inside_the_step(name, device):
    """The peak soil force at a coarse dt = 2e-4 s against the reference's soil force maximised on a 10 ns grid
    around its peak: the in-step refinement with dFs/dt (a grid maximum was 1e-4 to 1e-3 off here)."""
    soil = standard_soils()[name]
    options = lf.Options(dt=2e-4, duration=0.04, catch=True)
    ev = lf.run_reduced(device, soil, options)
    p = ref_params(device, soil)
    coarse = reference_solution(p, np.arange(0.0, 0.02, 1e-5), catch=True, duration=0.04)
    t_peak = coarse["t"][np.argmax(coarse["Fsoil"])]
    fine = reference_solution(p, t_peak + np.arange(-2e-5, 2e-5, 1e-8), catch=True, duration=0.04)
    assert rel(ev["soil_force_max_N"][0], np.max(fine["Fsoil"])) < 1e-7
