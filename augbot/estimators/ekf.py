"""``ekf``: a tightly coupled UWB + IMU extended Kalman filter per tag, on either motion model.

``estimators.ekf.motion_model`` picks the model from :data:`MOTION_MODELS`:

* ``differential_drive`` (:mod:`augbot.estimators.differential_drive`): heading = direction of
  travel, the compass fused, the forward acceleration driving the speed: the AlphaBot2, any robot
  on two wheels;
* ``holonomic`` (:mod:`augbot.estimators.holonomic`): constant velocity in x, y (and z with
  ``dimensions = 3``), the heading left out: a pushed trolley, a person carrying the tag, a drone.

Both are a :class:`~augbot.estimators.filter_bank.FilterBank` of one filter per tag, started,
gated and restarted alike, their ranges applied through the filter core
(:mod:`augbot.estimators.kalman`).
"""

from __future__ import annotations

from collections import Counter
from typing import Final

from augbot.config import EkfConfig
from augbot.estimators import Common, Estimator
from augbot.estimators.differential_drive import DifferentialDriveFilters
from augbot.estimators.holonomic import HolonomicFilters
from augbot.messages import Estimate, Message
from augbot.topics import IMU, UWB

NAME = "ekf"

#: ``motion_model`` → the filters that implement it.
MOTION_MODELS: Final[dict[str, type[DifferentialDriveFilters | HolonomicFilters]]] = {
    "differential_drive": DifferentialDriveFilters,
    "holonomic": HolonomicFilters,
}


class Ekf(Estimator):
    """The fused estimator: the configured motion model's filters; see the module docstring."""

    name = NAME
    inputs = (UWB, IMU)
    tunable = ("gate_sigma", "heading_std_deg", "accel_noise", "angular_accel_noise")

    def __init__(self, settings: EkfConfig, common: Common) -> None:
        #: Inputs or ranges not used, by reason (``gated`` are the NLoS rejections).
        self.rejected: Counter[str] = Counter()
        model = MOTION_MODELS[settings.motion_model]
        #: The per-tag filters of the configured motion model.
        self.bank: DifferentialDriveFilters | HolonomicFilters = model(
            settings, common, NAME, self.rejected
        )

    def retune(self, settings: EkfConfig, common: Common) -> None:
        """The gate and the noise densities from now on; the filters go on."""
        self.bank.retune(settings)

    def update(self, message: Message) -> list[Estimate]:
        """Predict and correct with one message; an estimate after each UWB frame."""
        return self.bank.update(message)
