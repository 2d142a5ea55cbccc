# phaser_ros parameters for the 'piezo' preset: written by tools/make_configs.py
# by the one design procedure, phaser_ros.core.actuator_id.design (do not edit by hand;
# CI: tools/make_configs.py --check).
# PZT bimorph (paper Sec. VIII-B). Command: drive voltage (normalised), amplitudes 0.5..3.5 peak (1:7), amplifier limit 5.0. Chain: input saturation -> symmetric Rayleigh-like Preisach (Gaussian bias spread 3, coercivity scale 2, weight 2.2) + unit linear gain -> lightly damped resonance 200 Hz (zeta 0.05, +20 dB peak). Mostly linear: hysteresis is 6 % (A=0.5) to 22 % (A=3.5) of the output; lag 1.5 deg at A=0.5 rising to 4 deg at A=3.5, phase flat within 0.3 deg from DC to about 10 Hz.

actuator:
  ros__parameters:
    preset: "piezo"
    rate_hz: 1000.0
    noise_std: 0.0

# phaser_ros controller parameters (phaser_ros.core.design)
# command_authority_gain: 1.76708
# crossover_hz: 42.6796
# design_feedforward_fixed: M 0.0024402, max|r-y| 0.01448, chatter 5.36e-08; PI fi=125 Hz, notch 200 Hz (ζz 0.159, ζp 1), lag 8.94 Hz x100, K 20.23
# design_feedforward_variable: M 0.0023507, max|r-y| 0.01481, chatter 5.37e-08; PI fi=125 Hz, notch 200 Hz (ζz 0.159, ζp 1), lag 8.94 Hz x100, K 20.23
# design_fixed: M 0.0023344, max|r-y| 0.01408, chatter 4.39e-08; PI fi=125 Hz, notch 200 Hz (ζz 0.159, ζp 1), lag 8.94 Hz x100, K 20.23
# design_gain_only: M 0.0026817, max|r-y| 0.01653, chatter 2.38e-08; PI fi=125 Hz, notch 200 Hz (ζz 0.159, ζp 1), lag 8.94 Hz x100, K 20.23
# design_inverse_preisach: M 0.00025907, max|r-y| 0.001709, chatter 2.49e-08; PI fi=125 Hz, notch 200 Hz (ζz 0.0531, ζp 1), lag 8.94 Hz x100, K 19.48
# design_inverse_preisach_fixed: M 0.00025075, max|r-y| 0.001778, chatter 2.91e-08; PI fi=125 Hz, notch 200 Hz (ζz 0.0531, ζp 1), lag 8.94 Hz x100, K 19.48
# design_inverse_preisach_variable: M 0.00024785, max|r-y| 0.001823, chatter 2.91e-08; PI fi=125 Hz, notch 200 Hz (ζz 0.0531, ζp 1), lag 8.94 Hz x100, K 19.48
# design_variable: M 0.0022018, max|r-y| 0.014, chatter 4.39e-08; PI fi=125 Hz, notch 200 Hz (ζz 0.159, ζp 1), lag 8.94 Hz x100, K 20.23
# gain_margin_db: 6.26231
# identified_amplitudes: [0.5, 1, 1.5, 2, 2.5, 3, 3.5]
# identified_lag_deg: [1.54148, 2.53346, 3.19634, 3.62655, 3.88882, 4.028, 4.07604]
# identified_resonance: 200 Hz, damping 0.0531
# implementation: lead
# inband_gain: 1.1263
# lag_at_nominal_deg: 2.53346
# loop_gain_limited_by: stability margins
# margin_data_up_to_hz: 490
# margins_if_mode_feedforward_fixed: GM 8.44 dB, PM 50.2 deg, Ms 1.704
# margins_if_mode_feedforward_variable: GM 8.44 dB, PM 50.2 deg, Ms 1.704
# margins_if_mode_fixed: GM 7.54 dB, PM 50.0 deg, Ms 1.829
# margins_if_mode_gain_only: GM 8.44 dB, PM 50.2 deg, Ms 1.704
# margins_if_mode_variable: GM 6.99 dB, PM 49.5 deg, Ms 1.922
# min_return_difference_in_operating_range: 66.7842
# model_file_of_recommended_mode: config/piezo.identification.json
# objective: M + 0.5 max|r-y| (eq. 22, simulated on the identified model: Preisach fit + resonance dynamics)
# objective_M: 0.00220184
# objective_chatter_ratio: 4.39192e-08
# objective_max_error: 0.0139992
# operating_hz: [0.5, 2]
# phase_margin_deg: 49.4808
# quasistatic_hz: [0.1, 10]
# recommended_mode: inverse_preisach
# recommended_phaser: variable
# requirements: GM >= 6 dB, PM >= 45 deg, Ms <= 2 on every one of 10 identified rows and on them with the resonance moved -10 % and +10 %, loop delay 1/rate + 1.2 ms; chatter <= 0.02; with every phaser (none, fixed, variable): safe to switch live
# ros_extra_loop_delay_s: 0.0012
# sensitivity_peak: 2
# shipped_mode: variable: lowest objective of gain_only, fixed, variable, feedforward_fixed, feedforward_variable (modes that need no model file)
# structure: PI fi=125 Hz, notch 200 Hz (ζz 0.159, ζp 1), lag 8.94 Hz x100
controller:
  ros__parameters:
    rate_hz: 1000.0  # Hz
    mode: "variable"
    loop_gain: 20.2270231979332  # command/output
    integral_hz: 125.0  # Hz
    feedforward_gain: 0.8878655061969328  # command/output
    band_hz: [0.1, 10.0]  # Hz
    order: 4
    refine: true
    angle_deg: 2.533459835051525  # deg
    table_amplitudes: [0.5341964869730704, 1.1262967116307763, 1.7620706646202298, 2.428694158432805, 3.11489060976473, 3.810999833058408, 4.509005017233366]  # output units (magnitude_source reference), else input units
    table_angles_deg: [1.541484439326945, 2.533459835051525, 3.196337566565, 3.6265485319775115, 3.888821388520138, 4.028000139521141, 4.076044544442366]  # deg
    magnitude_estimator: "loop"
    magnitude_source: "reference"
    estimator_dead_band: 0.005341964869730704  # units of magnitude_source
    interpolation: "pchip"
    command_min: -5.0  # input units
    command_max: 5.0  # input units
    rolloff_hz: 0.0  # Hz
    rolloff_order: 2
    anti_windup: true
    pd_frequency_hz: 1.0  # Hz
    hilbert_numtaps: 0
    integral_leak_hz: 0.0  # Hz
    notch_hz: 200.01133844807325  # Hz
    notch_zero_damping: 0.1593537652850726
    notch_pole_damping: 1.0
    lag_hz: 8.944271909999161  # Hz
    lag_ratio: 100.0
    model_file: ""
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
