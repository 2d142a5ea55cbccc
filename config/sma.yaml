# phaser_ros parameters for the 'sma' preset: written by tools/make_configs.py
# from phaser_ros.core.design.design_controller (do not edit by hand).
# Antagonist shape-memory-alloy pair (paper Sec. VIII-A). Command: normalised heating current, nominal amplitude 1.0 peak; the driver accepts up to 10.0 briefly (input saturation), i.e. headroom for a closed loop to push the slow thermal response. Chain: input saturation -> dead band 0.1 -> thermal first-order low-pass 2 Hz -> asymmetric Preisach (split-normal bias, coercivity 0.378) + 0.05 linear -> output saturation (-0.68, 0.55). Quasistatic first-harmonic lag 38 deg at the nominal amplitude; the lag falls with amplitude as the loops saturate. Hysteresis dominated; minor reversals below 0.76 (drive units) see only the 0.05 linear slope.

actuator:
  ros__parameters:
    preset: "sma"
    rate_hz: 200.0
    noise_std: 0.0

# phaser_ros controller parameters (phaser_ros.core.design)
# command_authority_gain: 5.72167
# crossover_hz: 7.16283
# delay_compensation_deg: 0
# feedforward_gain_error_max: 0.439605
# gain_margin_db: 87.0607
# gain_only_gain_margin_db: 103.325
# gain_only_phase_margin_deg: 37.0348
# identified_amplitudes: [0.7, 0.85, 1, 1.2, 1.4]
# identified_lag_deg: [48.9902, 42.8269, 38.1087, 31.5135, 26.5287]
# implementation: lead
# inband_gain: 0.757474
# lag_at_nominal_deg: 38.1087
# loop_gain_limited_by: stability margins
# low_frequency_boost: 8
# margin_data_up_to_hz: 98
# max_controller_phase_deg: 15.2667
# min_return_difference_in_operating_range: 17.1984
# operating_hz: [0.01, 0.1]
# phase_margin_deg: 76.7428
# quasistatic_hz: [0.005, 0.0227199]
# recommended_mode: variable
# sensitivity_peak: 1.05575
controller:
  ros__parameters:
    rate_hz: 200.0  # Hz
    mode: "variable"
    loop_gain: 5.260881419552779  # command/output
    integral_hz: 2.5646326117280953  # Hz
    feedforward_gain: 1.3201781325014552  # command/output
    band_hz: [0.005, 0.5]  # Hz
    order: 6
    refine: true
    angle_deg: 38.10866308215155  # deg
    table_amplitudes: [0.29713903986741413, 0.5893677623720825, 0.7574735373818182, 0.7705227986140194, 0.77477319523456]  # input units
    table_angles_deg: [48.990182539910414, 42.82694717054273, 38.10866308215155, 31.513535523935687, 26.528661229373853]  # deg
    magnitude_estimator: "loop"
    magnitude_source: "reference"
    estimator_dead_band: 0.0029713903986741414  # input units
    interpolation: "pchip"
    command_min: -10.0  # input units
    command_max: 10.0  # input units
    rolloff_hz: 0.0  # Hz
    rolloff_order: 2
    anti_windup: true
    pd_frequency_hz: 0.05  # Hz
    hilbert_numtaps: 0
    integral_leak_hz: 0.36637608738972793  # Hz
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
