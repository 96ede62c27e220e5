# 6p2z: six resonators as two cascaded triplets (cross couplings 1-3 and 4-6), 13 screws.
# Units: MHz, dB; couplings normalised (M_ij = BW_ij/BW); screw steps per unit action (1080°).
# NOTE: nominal values below are a provisional all-pole start; `cftool design` replaces them.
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
  resonators: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  couplings: [0.9619, 0.6564, 0.6184, 0.6564, 0.9619, 0.05, 0.05]
  source_coupling: 1.1237
  load_coupling: 1.1237
  qu: 3000.0
screws:
  resonator_step: 0.3
  coupling_step: 0.06
  tunable_ports: false
  crosstalk: {coupling_to_resonator: 0.1, resonator_to_coupling: 0.02}
  nonlinearity: 0.05
  end_stop: 4.0
detuning: {resonator: 0.8, coupling: 0.15}
non_tunable: {qu_rel: 0.2, port_rel: 0.01, parasitic: 0.003, drift_mhz: 0.1}
noise: {measurement: 0.001, qu_jitter_rel: 0.002, port_jitter_rel: 0.0002, drift_jitter_mhz: 0.005}
episode: {horizon: 100, success_bonus: 100.0}
