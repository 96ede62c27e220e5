# 6p2z: six resonators as two cascaded triplets (cross couplings 1-3 and 4-6), 13 screws.
# Units: MHz, dB; couplings normalised (M_ij = BW_ij/BW); screw steps per unit action (1080°).
# --- nominal design (written by `python -m cftool.design --filter 6p2z --write`; do not edit by hand) ---
# Method: generalised Chebyshev synthesis (6 poles, 2 transmission zeros, 26 dB) by
#   Levenberg-Marquardt on the coupling values, then at Qu = 3000 on a 10x finer grid: max worst
#   stopband margin s.t. return loss >= 26 dB, S21 >= mask + 0.2 dB and S21 >= mask at Qu = 2400
#   (bisection of least-squares fits), best of 2 zero guess(es).
# At nominal Qu = 3000 (fine grid): return loss 26.00 dB (mask margin +6.00 dB; ripple peaks between
#   26.00 and 26.00 dB); rejection -42.44 dB on 850-884 MHz, -42.44 dB on 916-950 MHz (mask -35 dB,
#   worst margin +7.44 dB); insertion loss -0.976 dB (margin +0.52 dB), -1.213 dB at the lowest
#   drawn Qu = 2400.
# Transmission zeros: 883.23, 916.72 MHz.
# All-pole filter of the same order (cross couplings 0), same method and margins, 26 dB return loss:
#   best rejection -23.83 dB on 850-884 MHz, -23.13 dB on 916-950 MHz, worst margin -11.87 dB: fails
#   the rejection masks.
# Best all-pole filter against the masks alone (no margins), 20 dB return loss: best rejection
#   -29.92 dB on 850-884 MHz, -29.21 dB on 916-950 MHz, worst margin -5.79 dB: fails the rejection
#   masks.
# Single-screw tolerances: the smallest offset of one screw alone (others tuned, nominal
#   non-tunables, either direction) at which the spec fails, in unit actions (1 = 1080 deg) and
#   degrees:
#   R1 0.2158 (233 deg), R2 0.0416 (45 deg), R3 0.0532 (57 deg), R4 0.0503 (54 deg),
#   R5 0.0482 (52 deg), R6 0.2262 (244 deg), K1-2 0.2945 (318 deg), K2-3 0.2021 (218 deg),
#   K3-4 0.2333 (252 deg), K4-5 0.1859 (201 deg), K5-6 0.3279 (354 deg), K1-3 0.7162 (773 deg),
#   K4-6 0.8957 (967 deg)
# --- end of nominal design ---
name: 6p2z
description: Six-pole, two-zero cavity filter (two cascaded triplets), 890-910 MHz.
grid: {start_mhz: 850.0, stop_mhz: 950.0, step_mhz: 1.0}
passband: {start_mhz: 890.0, stop_mhz: 910.0}
masks:
  - {parameter: S11, band_mhz: [890.0, 910.0], bound: "<=", level_db: -20.0}
  - {parameter: S21, band_mhz: [890.0, 910.0], bound: ">=", level_db: -1.5}
  - {parameter: S21, band_mhz: [850.0, 884.0], bound: "<=", level_db: -35.0}
  - {parameter: S21, band_mhz: [916.0, 950.0], bound: "<=", level_db: -35.0}
topology:
  couplings: [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [1, 3], [4, 6]]
  source: 1
  load: 6
nominal:
  resonators: [-0.000725975, -0.569408, 0.0658636, -0.0452849, 0.542094, 0.00161885]
  couplings: [0.853444, 0.54972, 0.61103, 0.551105, 0.824666, 0.429174, -0.396901]
  source_coupling: 1.1229
  load_coupling: 1.08741
  qu: 3000.0
# Calibrated values (how and the measurements: docs/calibration.md):
screws:
  resonator_step: 0.6  # calibrated on SAC (SB3 defaults) to the paper's regime (SAC 99.93 % at 100k); docs/calibration.md
  coupling_step: 0.12  # calibrated with resonator_step (0.30 / 6 % too easy for SAC); docs/calibration.md
  tunable_ports: false
  crosstalk: {coupling_to_resonator: 0.1, resonator_to_coupling: 0.02}
  nonlinearity: 0.05
  end_stop: 2.0  # +-1.2 on M_ii, +-24 % on couplings; at 4.0 Dreamer found an end-stop local optimum; docs/calibration.md
detuning: {resonator: 0.8, coupling: 0.15}
# ports, parasitics and drift calibrated so that returning the screws to theta* tunes 44 %, the oracle 100 %; docs/calibration.md
non_tunable: {qu_rel: 0.2, port_rel: 0.03, parasitic: 0.01, drift_mhz: 0.5}
noise: {measurement: 0.001, qu_jitter_rel: 0.002, port_jitter_rel: 0.0002, drift_jitter_mhz: 0.005}
episode: {horizon: 100, success_bonus: 100.0}
