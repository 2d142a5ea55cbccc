# phaser_ros parameters for the 'piezo' preset: written by tools/make_configs.py
# from phaser_ros.core.design.design_controller (do not edit by hand).
# PZT bimorph (paper Sec. VIII-B). Command: drive voltage (normalised), amplitudes 0.5..3.5 peak (1:7), amplifier limit 5.0. Chain: input saturation -> symmetric Rayleigh-like Preisach (Gaussian bias spread 3, coercivity scale 2, weight 2.2) + unit linear gain -> lightly damped resonance 200 Hz (zeta 0.05, +20 dB peak). Mostly linear: hysteresis is 6 % (A=0.5) to 22 % (A=3.5) of the output; lag 1.5 deg at A=0.5 rising to 4 deg at A=3.5, phase flat within 0.3 deg from DC to about 10 Hz.

actuator:
  ros__parameters:
    preset: "piezo"
    rate_hz: 1000.0
    noise_std: 0.0

# phaser_ros controller parameters (phaser_ros.core.design)
# command_authority_gain: 1.76697
# crossover_hz: nan
# delay_compensation_deg: 0
# feedforward_gain_error_max: 0.143826
# gain_margin_db: 4
# gain_only_gain_margin_db: 5.38582
# gain_only_phase_margin_deg: inf
# identified_amplitudes: [0.5, 1, 1.5, 2, 2.5, 3, 3.5]
# identified_lag_deg: [1.54155, 2.53356, 3.19647, 3.62671, 3.889, 4.02819, 4.07626]
# implementation: lead
# inband_gain: 1.1263
# lag_at_nominal_deg: 2.53356
# loop_gain_limited_by: stability margins
# low_frequency_boost: 2
# margin_data_up_to_hz: 490
# max_controller_phase_deg: 3.57504
# min_return_difference_in_operating_range: 1.65712
# operating_hz: [0.5, 2]
# phase_margin_deg: inf
# quasistatic_hz: [0.1, 10]
# recommended_mode: variable
# ros_extra_loop_delay_s: 0.003
# sensitivity_peak: 1.4539
controller:
  ros__parameters:
    rate_hz: 1000.0  # Hz
    mode: "variable"
    loop_gain: 0.2423764384023086  # command/output
    integral_hz: 128.04649399363174  # Hz
    feedforward_gain: 0.8878654177148827  # command/output
    band_hz: [0.1, 10.0]  # Hz
    order: 4
    refine: true
    angle_deg: 2.533564791049055  # deg
    table_amplitudes: [0.5341965088441981, 1.1262968238741862, 1.7620709384423794, 2.4286946518215116, 3.1148913657714985, 3.8110008827187922, 4.509006381650918]  # input units
    table_angles_deg: [1.5415495061517739, 2.533564791049055, 3.1964716632416224, 3.6267055066666467, 3.8889976974776617, 4.0281939996883, 4.076255188103287]  # deg
    magnitude_estimator: "loop"
    magnitude_source: "reference"
    estimator_dead_band: 0.005341965088441981  # input units
    interpolation: "pchip"
    command_min: -5.0  # input units
    command_max: 5.0  # input units
    rolloff_hz: 50.362699649123236  # Hz
    rolloff_order: 2
    anti_windup: true
    pd_frequency_hz: 1.0  # Hz
    hilbert_numtaps: 0
    integral_leak_hz: 128.04649399363174  # Hz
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
    kind: "sine"
    amplitude: 3.0
    frequency_hz: 1.0
    offset: 0.0
