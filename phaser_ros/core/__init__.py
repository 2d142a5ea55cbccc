"""Numerical core of phaser_ros: numpy and scipy only, never rclpy.

Modules
-------
preisach        Preisach hysteresis operator (turning-point stack + Everett
                function) and the relay-grid reference.
transducer      Plant of the paper's Fig. 6 (hysteresis in parallel with a
                linear filter, saturation, dead band, dynamics, noise) and the
                ``sma`` and ``piezo`` presets.
identification  Stepped-sine / sweep identification by lock-in correlation,
                flat-band detection and the phase-lag table phi(A).
phasers         Ideal, FIR-Hilbert, PD and phase-lead phasers.
variable_phaser Magnitude-scheduled lead phaser and magnitude estimators.
measures        Loop measures L and M (batch and streaming), eq. 22 summary.
loop_monitor    The monitors' shared core: one pair's measures fed with ns stamps
                (refusals counted), the input in force per channel at a stamp.
signals         Reference signals (sine, triangle, Fig. 18, sweeps).
control         Closed-loop phaser controller (PI + phaser + feed-forward).
supervisor      Per-cycle supervisory logic: stale feedback, self-stall, reference
                timeout, enable/disable, bumpless resync (times as arguments).
design          The paper's design procedure -> controller configuration.
"""
