# A user-defined filter: a four-pole in-line Chebyshev band-pass filter (no transmission zeros),
# 1800-1840 MHz, with 4 resonator screws and 3 coupling screws (7 screws).
#
# Use it wherever a built-in filter name works, with --spec instead of --filter:
#   cftool simulate --spec examples/custom_filter.yaml
#   cftool simulate --spec examples/custom_filter.yaml --detuned --seed 7 --plot custom.png
#
# Units: frequencies in MHz, levels in dB, couplings in the normalised units of the coupling matrix
# (M_ij = BW_ij / BW), port couplings as m = sqrt(R); screw steps are the change of a parameter per
# unit action (one unit = 1080 degrees of screw rotation). Every key is checked on load: a typo or a
# missing field is reported with the file and the field name.

# Short name (used in plots, tables, MLflow experiments) and a free-text description.
name: custom-4p0z
description: Four-pole in-line Chebyshev cavity filter (no transmission zeros), 1800-1840 MHz.

# The frequency grid the simulator, the masks and the agent's observation use:
# 1700..1940 MHz in 2 MHz steps = 121 points, so the observation has 8 * 121 = 968 floats.
grid: {start_mhz: 1700.0, stop_mhz: 1940.0, step_mhz: 2.0}

# The passband defines the normalisation of the coupling matrix: centre frequency f0 = the geometric
# centre sqrt(1800 * 1840) = 1819.9 MHz, bandwidth BW = 40 MHz (the low-pass band edges λ = ±1).
passband: {start_mhz: 1800.0, stop_mhz: 1840.0}

# The requirements a tuned filter meets; each is one bar on the plot and one row of `cftool simulate`.
# parameter: S11 or S21; band_mhz: [from, to] (must lie on the grid); bound "<=" (stay below) or
# ">=" (stay above) level_db. The nominal below has a 26 dB equiripple return loss (6 dB better than
# the -20 dB mask), 0.53 dB insertion loss at Qu = 2000 (~1 dB better than -1.5 dB) and -28.7 dB
# rejection at the closest stopband point (3.7 dB better than -25 dB): room to tune into.
masks:
  - {parameter: S11, band_mhz: [1800.0, 1840.0], bound: "<=", level_db: -20.0}   # return loss
  - {parameter: S21, band_mhz: [1800.0, 1840.0], bound: ">=", level_db: -1.5}    # insertion loss
  - {parameter: S21, band_mhz: [1700.0, 1760.0], bound: "<=", level_db: -25.0}   # lower rejection
  - {parameter: S21, band_mhz: [1880.0, 1940.0], bound: "<=", level_db: -25.0}   # upper rejection

# Which resonators couple: 1-based pairs, one coupling screw each (named K1-2, K2-3, K3-4).
# A cross coupling such as [1, 4] would add transmission zeros (and one more screw).
# source / load: the resonators the input and output ports attach to.
topology:
  couplings: [[1, 2], [2, 3], [3, 4]]
  source: 1
  load: 4

# The tuned (nominal) filter. Synthesised in closed form from the Chebyshev low-pass prototype for
# 26 dB return loss (g0..g5 = 1, 0.7237, 1.2074, 1.3349, 0.6547, 1.1055):
#   M_i,i+1 = 1 / sqrt(g_i * g_i+1),   source_coupling = 1 / sqrt(g0 * g1),   load_coupling = 1 / sqrt(g4 * g5)
# resonators: M_ii, the normalised detuning of each resonator from f0 (0 = synchronously tuned);
# couplings: in the order of topology.couplings; qu: the nominal unloaded quality factor.
nominal:
  resonators: [0.0, 0.0, 0.0, 0.0]
  couplings: [1.0697, 0.7877, 1.0697]
  source_coupling: 1.1755
  load_coupling: 1.1755
  qu: 2000.0

# The screw model: p = p_nominal + S * g(θ − θ*), g(d) = d + nonlinearity * d².
# resonator_step: ΔM_ii per unit action (0.25 ≈ 5 MHz here); coupling_step: relative change of a
# coupling per unit action; tunable_ports: false, so the port couplings are fixed (non-tunable);
# crosstalk: a coupling screw also shifts the two resonators it couples (ΔM_ii per ΔM_ij), a resonator
# screw slightly changes its adjacent couplings (relative, per unit action);
# nonlinearity: the quadratic term of g; end_stop: how far (unit actions) a screw turns either way.
screws:
  resonator_step: 0.25
  coupling_step: 0.05
  tunable_ports: false
  crosstalk: {coupling_to_resonator: 0.1, resonator_to_coupling: 0.02}
  nonlinearity: 0.05
  end_stop: 4.0

# Initial detuning of every episode, drawn uniformly: resonators ±0.8 in M_ii, couplings ±15 %.
detuning: {resonator: 0.8, coupling: 0.15}

# Per-instance parameters no screw reaches, drawn at every reset: Qu ±20 %, the fixed port couplings
# ±1 % (about 1 dB of return loss per 1 %: keep this small), parasitic couplings between resonators
# at most two apart that the topology does not couple (±0.003), and a common drift of ±0.2 MHz.
non_tunable: {qu_rel: 0.2, port_rel: 0.01, parasitic: 0.003, drift_mhz: 0.2}

# Per-step stochasticity of the environment: complex Gaussian measurement noise (std of Re and Im;
# 0.001 ≈ −60 dB) and small random walks of Qu, the port couplings and the drift.
noise: {measurement: 0.001, qu_jitter_rel: 0.002, port_jitter_rel: 0.0002, drift_jitter_mhz: 0.01}

# Episodes: truncated after `horizon` steps; `success_bonus` is added (and the episode terminates)
# when every mask is met. reward_scale (optional) defaults to 1 / (number of mask points).
episode: {horizon: 100, success_bonus: 100.0}
