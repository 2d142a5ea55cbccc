# phaser_ros parameters for the 'sma' preset: written by tools/make_configs.py
# by the one design procedure, phaser_ros.core.actuator_id.design (do not edit by hand;
# CI: tools/make_configs.py --check).
# Antagonist shape-memory-alloy pair (paper Sec. VIII-A). Command: normalised heating current, nominal amplitude 1.0 peak; the driver accepts up to 10.0 briefly (input saturation), i.e. headroom for a closed loop to push the slow thermal response. Chain: input saturation -> dead band 0.1 -> thermal first-order low-pass 2 Hz -> asymmetric Preisach (split-normal bias, coercivity 0.378) + 0.05 linear -> output saturation (-0.68, 0.55). Quasistatic first-harmonic lag 38 deg at the nominal amplitude; the lag falls with amplitude as the loops saturate. Hysteresis dominated; minor reversals below 0.76 (drive units) see only the 0.05 linear slope.

actuator:
  ros__parameters:
    preset: "sma"
    rate_hz: 200.0
    noise_std: 0.0

# phaser_ros controller parameters (phaser_ros.core.design)
# command_authority_gain: 5.72075
# crossover_hz: 6.46461
# design_feedforward_fixed: M 0.031446, max|r-y| 0.158, chatter 1.77e-06; PI fi=0.2 Hz, lag 4 Hz x10, K 3.385
# design_feedforward_variable: M 0.031696, max|r-y| 0.146, chatter 0.000239; PI fi=0.2 Hz, lag 4 Hz x10, K 3.385
# design_fixed: M 0.026552, max|r-y| 0.09659, chatter 3.74e-06; PI fi=0.2 Hz, lag 4 Hz x10, K 3.385
# design_gain_only: M 0.037907, max|r-y| 0.2517, chatter 3.41e-08; PI fi=0.2 Hz, lag 4 Hz x10, K 3.385
# design_inverse_preisach: M 0.0020038, max|r-y| 0.0246, chatter 1.22e-06; PI fi=0.2 Hz, lag 4 Hz x10, K 3.385
# design_inverse_preisach_fixed: M 0.0013482, max|r-y| 0.01929, chatter 2.98e-07; PI fi=0.2 Hz, lag 4 Hz x10, K 3.385
# design_inverse_preisach_variable: M 0.0013403, max|r-y| 0.01855, chatter 1.98e-07; PI fi=0.2 Hz, lag 4 Hz x10, K 3.385
# design_variable: M 0.026139, max|r-y| 0.08007, chatter 2.28e-05; PI fi=0.2 Hz, lag 4 Hz x10, K 3.385
# gain_margin_db: 12.0443
# identified_amplitudes: [0.7, 0.85, 1, 1.2, 1.4]
# identified_lag_deg: [49.0535, 42.8903, 38.172, 31.5768, 26.5919]
# identified_resonance: none
# implementation: lead
# inband_gain: 0.757473
# lag_at_nominal_deg: 38.172
# loop_gain_limited_by: stability margins
# margin_data_up_to_hz: 95
# margins_if_mode_feedforward_fixed: GM 32.67 dB, PM 46.2 deg, Ms 1.585
# margins_if_mode_feedforward_variable: GM 32.67 dB, PM 46.2 deg, Ms 1.585
# margins_if_mode_fixed: GM 16.83 dB, PM 47.4 deg, Ms 1.558
# margins_if_mode_gain_only: GM 32.67 dB, PM 46.2 deg, Ms 1.585
# margins_if_mode_variable: GM 12.04 dB, PM 45.0 deg, Ms 1.788
# min_return_difference_in_operating_range: 7.78266
# model_file_of_recommended_mode: config/sma.identification.json
# objective: M + 0.5 max|r-y| (eq. 22, simulated on the identified model: Preisach fit + lowpass dynamics)
# objective_M: 0.0261392
# objective_chatter_ratio: 2.28045e-05
# objective_max_error: 0.0800686
# operating_hz: [0.01, 0.1]
# phase_margin_deg: 45
# quasistatic_hz: [0.01, 0.02]
# recommended_mode: inverse_preisach_variable
# recommended_phaser: variable
# requirements: GM >= 6 dB, PM >= 45 deg, Ms <= 2 on every one of 8 identified rows, loop delay 1/rate + 1.2 ms; chatter <= 0.02; with every phaser (none, fixed, variable): safe to switch live
# ros_extra_loop_delay_s: 0.0012
# sensitivity_peak: 1.78812
# shipped_mode: variable: lowest objective of gain_only, fixed, variable, feedforward_fixed, feedforward_variable (modes that need no model file)
# structure: PI fi=0.2 Hz, lag 4 Hz x10
controller:
  ros__parameters:
    rate_hz: 200.0  # Hz
    mode: "variable"
    loop_gain: 3.3853205991674957  # command/output
    integral_hz: 0.2  # Hz
    feedforward_gain: 1.3201795949000519  # command/output
    band_hz: [0.005, 0.5]  # Hz
    order: 6
    refine: true
    angle_deg: 38.1719834504418  # deg
    table_amplitudes: [0.29713365255455454, 0.5893614573153977, 0.7574726983079207, 0.7705221508519277, 0.7747725311900204]  # output units (magnitude_source reference), else input units
    table_angles_deg: [49.0535094324547, 42.890273173379036, 38.1719834504418, 31.576831598931065, 26.591904678289723]  # deg
    magnitude_estimator: "loop"
    magnitude_source: "reference"
    estimator_dead_band: 0.0029713365255455457  # units of magnitude_source
    interpolation: "pchip"
    command_min: -10.0  # input units
    command_max: 10.0  # input units
    rolloff_hz: 0.0  # Hz
    rolloff_order: 2
    anti_windup: true
    pd_frequency_hz: 0.05  # Hz
    hilbert_numtaps: 0
    integral_leak_hz: 0.0  # Hz
    notch_hz: 0.0  # Hz
    notch_zero_damping: 0.05
    notch_pole_damping: 0.7
    lag_hz: 4.0  # Hz
    lag_ratio: 10.0
    model_file: ""
    setpoint_min: -0.68
    setpoint_max: 0.55
    displacement_timeout_s: 0.05
    safe_command: 0.0

monitor:
  ros__parameters:
    sample_rate_hz: 200.0
    expected_rate_hz: 200.0

setpoint:
  ros__parameters:
    rate_hz: 200.0
    kind: "sine"
    amplitude: 0.3
    frequency_hz: 0.1
    offset: -0.05
