# 8p4z: eight resonators as two cascaded quadruplets (cross couplings 1-4 and 5-8), tunable input and
# output couplings: 8 + 9 + 2 = 19 screws.
# Units: MHz, dB; couplings normalised (M_ij = BW_ij/BW); screw steps per unit action (1080°).
# --- nominal design (written by `python -m cftool.design --filter 8p4z --write`; do not edit by hand) ---
# Method: generalised Chebyshev synthesis (8 poles, 4 transmission zeros, 26 dB) by
#   Levenberg-Marquardt on the coupling values, then at Qu = 2500 on a 10x finer grid: max worst
#   stopband margin s.t. return loss >= 26 dB, S21 >= mask + 0.2 dB and S21 >= mask at Qu = 2000
#   (bisection of least-squares fits), best of 2 zero guess(es).
# At nominal Qu = 2500 (fine grid): return loss 26.00 dB (mask margin +6.00 dB; ripple peaks between
#   26.00 and 29.44 dB); rejection -68.38 dB on 4600-4750 MHz, -68.38 dB on 5050-5200 MHz (mask -55
#   dB, worst margin +13.38 dB); insertion loss -1.204 dB (margin +0.30 dB), -1.500 dB at the lowest
#   drawn Qu = 2000.
# Transmission zeros: 4721.61, 4749.89, 5052.69, 5083.07 MHz.
# All-pole filter of the same order (cross couplings 0), same method and margins, 26 dB return loss:
#   best rejection -36.55 dB on 4600-4750 MHz, -34.99 dB on 5050-5200 MHz, worst margin -20.01 dB:
#   fails the rejection masks.
# Best all-pole filter against the masks alone (no margins), 20 dB return loss: best rejection
#   -42.67 dB on 4600-4750 MHz, -41.10 dB on 5050-5200 MHz, worst margin -13.90 dB: fails the
#   rejection masks.
# Single-screw tolerances: the smallest offset of one screw alone (others tuned, nominal
#   non-tunables, either direction) at which the spec fails, in unit actions (1 = 1080 deg) and
#   degrees:
#   R1 0.4225 (456 deg), R2 0.1285 (139 deg), R3 0.1055 (114 deg), R4 0.0976 (105 deg),
#   R5 0.1011 (109 deg), R6 0.1307 (141 deg), R7 0.1495 (161 deg), R8 0.4627 (500 deg),
#   K1-2 0.7163 (774 deg), K2-3 0.4126 (446 deg), K3-4 0.4171 (451 deg), K4-5 0.4106 (443 deg),
#   K5-6 0.5833 (630 deg), K6-7 0.4618 (499 deg), K7-8 0.8210 (887 deg), K1-4 3.0999 (3348 deg),
#   K5-8 2.3008 (2485 deg), Kin 0.8546 (923 deg), Kout 0.9434 (1019 deg)
# --- end of nominal design ---
name: 8p4z
description: Eight-pole, four-zero cavity filter (two cascaded quadruplets), 4800-5000 MHz.
grid: {start_mhz: 4600.0, stop_mhz: 5200.0, step_mhz: 5.0}
passband: {start_mhz: 4800.0, stop_mhz: 5000.0}
masks:
  - {parameter: S11, band_mhz: [4800.0, 5000.0], bound: "<=", level_db: -20.0}
  - {parameter: S21, band_mhz: [4800.0, 5000.0], bound: ">=", level_db: -1.5}
  - {parameter: S21, band_mhz: [4600.0, 4750.0], bound: "<=", level_db: -55.0}
  - {parameter: S21, band_mhz: [5050.0, 5200.0], bound: "<=", level_db: -55.0}
topology:
  couplings: [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 8], [1, 4], [5, 8]]
  source: 1
  load: 8
nominal:
  resonators: [-0.00177445, -0.000698621, 0.000139391, -0.000388443, 0.000348832, -0.000245991, 0.000792295, 0.00199303]
  couplings: [0.911196, 0.6968, 0.543972, 0.548224, 0.524424, 0.736441, 0.887036, -0.124198, -0.195777]
  source_coupling: 1.0986
  load_coupling: 1.08915
  qu: 2500.0
# Calibrated values (how and the measurements: docs/calibration.md; SAC's curves: docs/results-8p4z.md):
screws:
  resonator_step: 0.6  # calibrated on SAC (SB3 defaults): seed 0 98.8 % at 700k, as the paper's SAC (93 %); docs/calibration.md
  coupling_step: 0.12  # calibrated with resonator_step (0.30 / 6 % was easier for SAC than the paper's); docs/calibration.md
  tunable_ports: true
  port_step: 0.12  # calibrated with coupling_step; docs/calibration.md
  crosstalk: {coupling_to_resonator: 0.1, resonator_to_coupling: 0.02}
  nonlinearity: 0.05
  end_stop: 2.0  # +-1.2 travel, as 6p2z's (the former 4.0 with 0.3 steps gave the same travel); docs/calibration.md
detuning: {resonator: 0.8, coupling: 0.15, port: 0.15}
# parasitics and drift calibrated so that returning the screws to theta* tunes 35 %, the oracle 100 %; docs/calibration.md
non_tunable: {qu_rel: 0.2, parasitic: 0.01, drift_mhz: 5.0}
# measurement noise 1e-4 (-80 dB): at 1e-3 the noise alone crosses the -55 dB rejection mask; docs/calibration.md
noise: {measurement: 0.0001, qu_jitter_rel: 0.002, drift_jitter_mhz: 0.05}
episode: {horizon: 100, success_bonus: 100.0}
