"""What every Kalman estimator's section holds: the range gate, the process noise and when a
filter that has lost its way restarts (``[estimators.ekf]`` and ``[estimators.rigid_body]``)."""

from __future__ import annotations

from pydantic import Field

from augbot.core.settings import EstimatorSettings, PositiveFloat


class FilterSettings(EstimatorSettings):
    """A Kalman estimator's gate, process noise and restart."""

    #: Ranges whose normalised innovation exceeds this many sigmas are rejected (NLoS gate).
    gate_sigma: PositiveFloat = 3.5
    #: Process noise: acceleration spectral density (m/s²/√Hz).
    accel_noise: PositiveFloat = 0.5
    #: Process noise of the turn rate (rad/s²/√Hz).
    angular_accel_noise: PositiveFloat = 2.0
    #: Frames in a row in which most ranges fail the gate, after which the filter (not the
    #: anchors) is taken to be wrong and restarts from that frame's least-squares fix (the rigid
    #: body: that many frames of each of its tags).
    restart_after_bad_frames: int = Field(default=3, ge=1)
    #: Learn each tag's range noise from the filter's innovations, starting from
    #: ``estimators.range_std_m`` (ranges biased by several configured sigmas are then weighted
    #: down, not gated away); off: every range has the configured noise (see
    #: augbot.estimators.kalman.noise).
    learn_noise: bool = True
    #: Estimate the ranges' common offset (m) as a state: every uncalibrated range is long by
    #: about the same amount (the antenna delay), which a tag among anchors on all sides tells
    #: apart from its position (the EKF: both its planar models; the rigid body). Not with
    #: calibrated ranges (``range_bias_m`` or ``link_bias_m`` set): calibration took it out.
    range_offset: bool = True
