"""Physical and normative constants (SI units)."""

#: Acceleration of gravity g [m/s^2], as used in the paper's eqs (11), (13), (18).
GRAVITY = 9.81

#: Nominal contact stress sigma [Pa] of the Evd evaluation (0.1 MN/m^2, TP BF-StB B 8.3).
EVD_STRESS = 0.1e6

#: Factor of the Evd formula Evd = 1.5 r sigma / s_max (rigid plate, nu about 0.21).
EVD_FACTOR = 1.5
