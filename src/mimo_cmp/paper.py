"""The reference paper's numbers, in one place, each with where it is stated.

Men, Zhang, Zhou, Ye, "Wafer back pressure control and optimization in the
CMP process" (the seed paper of this project). Pressures in psi as printed.
"""

from __future__ import annotations

#: Static valve/chamber gain, kPa/V (section 4: 1.5 V gives 15 kPa).
K_KPA_PER_V = 10.0
#: Identified time constants T1..T4, s (section 4).
TIME_CONSTANTS_S = (0.30, 0.26, 0.24, 0.16)
#: Command step used for the identification, V (section 4).
IDENT_STEP_V = 1.5
#: Step of Fig. 9 (first-order fit against the experiment), kPa.
FIG9_STEP_KPA = 20.0
#: Pressure of the pre-inflated neighbours, psi (sections 4 and 5).
PREINFLATE_PSI = 3.5
#: Valve response time, s (section 4).
VALVE_RESPONSE_S = 0.1
#: Open-loop settling time lower bound, s (section 5: "exceeds 2 s").
OPEN_LOOP_SETTLING_MIN_S = 2.0
#: Steady-state error specification, psi (section 5).
SSE_SPEC_PSI = 0.02
#: Response-time specification, s (section 5: "under 1.5 s").
RESPONSE_SPEC_S = 1.5

#: Table 1: (set pressure psi, steady-state error psi, response time s), chamber 1,
#: chamber 2 pre-inflated, Table 2 gains of chamber 1 (Kp 8, Ki 5).
TABLE1 = (
    (0.5, 0.0198, 0.544),
    (0.6, 0.0160, 0.588),
    (0.7, 0.0030, 0.675),
    (1.0, 0.0184, 0.730),
    (1.5, 0.0155, 0.802),
    (1.8, 0.0198, 0.769),
    (1.9, 0.0063, 0.803),
    (2.0, 0.0078, 0.910),
)
#: Table 2 (tuned, neighbours pre-inflated): Kp, Ki per chamber.
TABLE2 = {"kp": (8.0, 12.0, 15.0, 11.0), "ki": (5.0, 6.0, 6.0, 6.0)}
#: Table 3 (optimised, neighbours inflated together): Kp, Ki per chamber.
TABLE3 = {"kp": (5.0, 11.0, 12.0, 11.0), "ki": (5.0, 6.0, 6.0, 6.0)}
#: Fig. 12: all chambers inflated at once to these pressures, psi.
FIG12_SET_PSI = (0.5, 1.0, 1.5, 2.0)
