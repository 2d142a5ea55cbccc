# phaser_ros parameters for the 'sma' preset: written by tools/make_configs.py
# from phaser_ros.core.design.design_controller (do not edit by hand).
# Antagonist shape-memory-alloy pair (paper Sec. VIII-A). Command: normalised heating current, nominal amplitude 1.0 peak; the driver accepts up to 10.0 briefly (input saturation), i.e. headroom for a closed loop to push the slow thermal response. Chain: input saturation -> dead band 0.1 -> thermal first-order low-pass 2 Hz -> asymmetric Preisach (split-normal bias, coercivity 0.378) + 0.05 linear -> output saturation (-0.68, 0.55). Quasistatic first-harmonic lag 38 deg at the nominal amplitude; the lag falls with amplitude as the loops saturate. Hysteresis dominated; minor reversals below 0.76 (drive units) see only the 0.05 linear slope.

actuator:
  ros__parameters:
    preset: "sma"
    rate_hz: 200.0
    noise_std: 0.0

# phaser_ros controller parameters (phaser_ros.core.design)
# command_authority_gain: 5.72126
# crossover_hz: 0.00245464
# delay_compensation_deg: 0
# feedforward_gain_error_max: 0.439615
# gain_margin_db: 6.15644
# gain_only_gain_margin_db: 19.9815
# gain_only_phase_margin_deg: 45.0405
# identified_amplitudes: [0.7, 0.85, 1, 1.2, 1.4]
# identified_lag_deg: [49.0535, 42.8903, 38.172, 31.5768, 26.5919]
# implementation: lead
# inband_gain: 0.757473
# lag_at_nominal_deg: 38.172
# loop_gain_limited_by: stability margins
# low_frequency_boost: 64
# margin_data_up_to_hz: 95
# max_controller_phase_deg: 20
# min_return_difference_in_operating_range: 2.93945
# operating_hz: [0.01, 0.1]
# phase_margin_deg: 35.0001
# quasistatic_hz: [0.01, 0.02]
# recommended_mode: variable
# ros_extra_loop_delay_s: 0.003
# sensitivity_peak: 1.93702
controller:
  ros__parameters:
    rate_hz: 200.0  # Hz
    mode: "fixed"
    loop_gain: 0.07892519994458248  # command/output
    integral_hz: 17.309107742564123  # Hz
    feedforward_gain: 1.32017966079147  # command/output
    band_hz: [0.005, 0.5]  # Hz
    order: 6
    refine: true
    angle_deg: 38.171983891876245  # deg
    table_amplitudes: [0.29713365255455454, 0.5893614573153975, 0.7574726605017404, 0.7705221508519279, 0.7747725311900204]  # input units
    table_angles_deg: [49.053509432454696, 42.89027317337905, 38.171983891876245, 31.57683159893108, 26.59190467828973]  # deg
    magnitude_estimator: "loop"
    magnitude_source: "reference"
    estimator_dead_band: 0.0029713365255455457  # input units
    interpolation: "pchip"
    command_min: -10.0  # input units
    command_max: 10.0  # input units
    rolloff_hz: 0.0  # Hz
    rolloff_order: 2
    anti_windup: true
    pd_frequency_hz: 0.05  # Hz
    hilbert_numtaps: 0
    integral_leak_hz: 0.27474774194546225  # Hz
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
