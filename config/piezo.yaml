# phaser_ros parameters for the 'piezo' preset: written by tools/make_configs.py
# from phaser_ros.core.design.design_controller (do not edit by hand).
# PZT bimorph (paper Sec. VIII-B). Command: drive voltage (normalised), amplitudes 0.5..3.5 peak (1:7), amplifier limit 5.0. Chain: input saturation -> symmetric Rayleigh-like Preisach (Gaussian bias spread 3, coercivity scale 2, weight 2.2) + unit linear gain -> lightly damped resonance 200 Hz (zeta 0.05, +20 dB peak). Mostly linear: hysteresis is 6 % (A=0.5) to 22 % (A=3.5) of the output; lag 1.5 deg at A=0.5 rising to 4 deg at A=3.5, phase flat within 0.3 deg from DC to about 10 Hz.

actuator:
  ros__parameters:
    preset: "piezo"
    rate_hz: 1000.0
    noise_std: 0.0

# phaser_ros controller parameters (phaser_ros.core.design)
# command_authority_gain: 1.77641
# crossover_hz: 45.2337
# delay_compensation_deg: 0
# feedforward_gain_error_max: 0.143826
# gain_margin_db: 8.10722
# gain_only_gain_margin_db: 9.41883
# gain_only_phase_margin_deg: 80.4906
# identified_amplitudes: [0.5, 1, 1.5, 2, 2.5, 3, 3.5]
# identified_lag_deg: [1.51263, 2.50468, 3.16762, 3.59788, 3.8602, 3.99942, 4.04751]
# implementation: lead
# inband_gain: 1.12598
# lag_at_nominal_deg: 2.50468
# loop_gain_limited_by: stability margins
# low_frequency_boost: 2
# margin_data_up_to_hz: 490
# max_controller_phase_deg: 2.63019
# min_return_difference_in_operating_range: 2.13034
# operating_hz: [0.5, 1]
# phase_margin_deg: 62.1177
# quasistatic_hz: [0.1, 6.16155]
# recommended_mode: variable
# sensitivity_peak: 2
controller:
  ros__parameters:
    rate_hz: 1000.0  # Hz
    mode: "variable"
    loop_gain: 0.47767236110891476  # command/output
    integral_hz: 43.53716143012254  # Hz
    feedforward_gain: 0.8881168642751939  # command/output
    band_hz: [0.1, 10.0]  # Hz
    order: 4
    refine: true
    angle_deg: 2.504683064077706  # deg
    table_amplitudes: [0.5340453244144405, 1.1259779430223023, 1.7615719714837814, 2.4280069044937402, 3.114009384485815, 3.809921982419981, 4.507730166738074]  # input units
    table_angles_deg: [1.512628605367754, 2.504683064077706, 3.1676216195193048, 3.597882795855242, 3.860200204825406, 3.9994209791077484, 4.047506722374424]  # deg
    magnitude_estimator: "loop"
    magnitude_source: "reference"
    estimator_dead_band: 0.005340453244144405  # input units
    interpolation: "pchip"
    command_min: -5.0  # input units
    command_max: 5.0  # input units
    rolloff_hz: 50.362699649123236  # Hz
    rolloff_order: 2
    anti_windup: true
    pd_frequency_hz: 1.0  # Hz
    hilbert_numtaps: 0
    integral_leak_hz: 43.53716143012254  # Hz
    setpoint_min: -6.0
    setpoint_max: 6.0
    displacement_timeout_s: 0.05
    safe_command: 0.0

monitor:
  ros__parameters:
    sample_rate_hz: 1000.0
    expected_rate_hz: 1000.0

setpoint:
  ros__parameters:
    rate_hz: 1000.0
