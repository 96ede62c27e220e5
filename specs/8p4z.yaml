# 8p4z: eight resonators as two cascaded quadruplets (cross couplings 1-4 and 5-8), tunable input and
# output couplings: 8 + 9 + 2 = 19 screws.
# Units: MHz, dB; couplings normalised (M_ij = BW_ij/BW); screw steps per unit action (1080°).
# NOTE: nominal values below are a provisional all-pole start; `cftool design` replaces them.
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
  resonators: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  couplings: [0.929, 0.6276, 0.5757, 0.5649, 0.5757, 0.6276, 0.929, -0.05, -0.05]
  source_coupling: 1.1059
  load_coupling: 1.1059
  qu: 2500.0
screws:
  resonator_step: 0.3
  coupling_step: 0.06
  tunable_ports: true
  port_step: 0.06
  crosstalk: {coupling_to_resonator: 0.1, resonator_to_coupling: 0.02}
  nonlinearity: 0.05
  end_stop: 4.0
detuning: {resonator: 0.8, coupling: 0.15, port: 0.15}
non_tunable: {qu_rel: 0.2, parasitic: 0.003, drift_mhz: 1.0}
noise: {measurement: 0.001, qu_jitter_rel: 0.002, drift_jitter_mhz: 0.05}
episode: {horizon: 100, success_bonus: 100.0}
