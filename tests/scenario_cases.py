"""Scenario files shared by test_cli.py and test_scenario.py."""

#: A valid scenario: short records so that a CLI run compiles and runs in a few seconds.
GOOD = """\
[device]
drop_height = 0.72

[soil]
model = "sawtooth+nearfield"
E_dyn_l = 8e7
E_dyn_u = 1.6e8
K_p = 8e7

[simulation]
duration = 0.03
drops = 2
"""

_CONE = '[soil]\nmodel = "cone"\nE_dyn = 8e7\n'

#: Bad scenarios: id -> (TOML text, field the error names, fragment of the allowed range or fix).
BAD = {
    "typo_device_key": (_CONE + "[device]\ndrop_mas = 10.0\n", "device.drop_mas", "allowed: drop_mass"),
    "typo_simulation_key": (_CONE + "[simulation]\nduraton = 0.03\n", "simulation.duraton", "allowed: dt, duration"),
    "typo_section": (_CONE + "[simulaton]\ndt = 1e-5\n", "simulaton", "allowed sections"),
    "key_of_other_model": (_CONE + "K_p = 8e7\n", "soil.K_p", "does not belong to model 'cone'"),
    "key_lumped_in_cone": (_CONE + "C = 1e4\n", "soil.C", "does not belong"),
    "missing_model": ("[soil]\nE_dyn = 8e7\n", "soil.model", "one of: cone"),
    "unknown_model": ('[soil]\nmodel = "conee"\nE_dyn = 8e7\n', "soil.model", "one of: cone"),
    "missing_E_dyn_l": ('[soil]\nmodel = "sawtooth+nearfield"\nE_dyn_u = 1.6e8\nK_p = 8e7\n', "soil.E_dyn_l", "> 0 Pa"),
    "missing_K_p": ('[soil]\nmodel = "nearfield"\nE_dyn = 8e7\n', "soil.K_p", "> 0 N/m"),
    "drop_mass_zero": (_CONE + "[device]\ndrop_mass = 0.0\n", "device.drop_mass", "> 0 kg"),
    "plate_mass_negative": (_CONE + "[device]\nplate_mass = -15.0\n", "device.plate_mass", "> 0 kg"),
    "poisson_half": (_CONE + "poisson = 0.5\n", "soil.poisson", ">= 0 and < 0.5"),
    "poisson_negative": (_CONE + "poisson = -0.1\n", "soil.poisson", ">= 0 and < 0.5"),
    "E_dyn_negative": ('[soil]\nmodel = "cone"\nE_dyn = -8e7\n', "soil.E_dyn", "> 0 Pa"),
    "E_dyn_u_zero": ('[soil]\nmodel = "sawtooth"\nE_dyn_l = 8e7\nE_dyn_u = 0\n', "soil.E_dyn_u", "> 0 Pa"),
    "E_dyn_string": ('[soil]\nmodel = "cone"\nE_dyn = "8e7"\n', "soil.E_dyn", "must be a number"),
    "dt_too_coarse": (_CONE + "[simulation]\ndt = 1e-3\n", "simulation.dt", "dt must be <="),
    "dt_negative": (_CONE + "[simulation]\ndt = -1e-5\n", "simulation.dt", "> 0"),
    "drops_float": (_CONE + "[simulation]\ndrops = 2.5\n", "simulation.drops", "integer in [1, 1000]"),
    "switching_unknown": (_CONE + '[simulation]\nswitching = "fuzzy"\n', "simulation.switching", "masked"),
    "malformed_toml": ('[soil]\nmodel = "cone"\nE_dyn = 8e7 x\n', "scenario", "line 3"),
}
