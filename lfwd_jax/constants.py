"""Physical and normative constants (SI units)."""

#: Acceleration of gravity g [m/s^2], as used in the paper's eqs (11), (13), (18).
GRAVITY = 9.81

#: Standard gravity g_n [m/s^2] (CGPM 1901, exact): the unit "g" of an accelerometer's output, by which a
#: record's ``plate_acceleration_g`` column is converted (records.UNIT_COLUMNS); not the model's GRAVITY.
STANDARD_GRAVITY = 9.80665

#: Nominal contact stress sigma [Pa] of the Evd evaluation (0.1 MN/m^2, TP BF-StB B 8.3).
EVD_STRESS = 0.1e6

#: Factor of the Evd formula Evd = 1.5 r sigma / s_max (rigid plate, nu about 0.21).
EVD_FACTOR = 1.5
