"""``ekf``: a tightly coupled UWB + IMU extended Kalman filter per tag, on either motion model.

``estimators.ekf.motion_model`` picks the model from :data:`MOTION_MODELS`:

* ``auto``, the default (:mod:`augbot.estimators.multiple_model`): both below side by side,
  weighted per tag by how well each predicts the ranges;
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
from collections.abc import Mapping
from typing import Final, Literal, Self

from pydantic import model_validator

from augbot.core.settings import PositiveFloat, RobustSettings
from augbot.estimators import Common, Estimator
from augbot.estimators.differential_drive import DifferentialDriveFilters
from augbot.estimators.holonomic import HolonomicFilters
from augbot.estimators.kalman import compiled
from augbot.estimators.kalman.settings import FilterSettings
from augbot.estimators.multiple_model import MultipleModelFilters
from augbot.messages import Estimate, Message
from augbot.topics import IMU, UWB

NAME = "ekf"


class EkfConfig(FilterSettings, RobustSettings):
    """``ekf``: tightly coupled UWB + IMU extended Kalman filter.

    State x, y, heading, speed, turn rate. Predicts on each IMU sample (the forward acceleration
    drives the speed), updates on the compass heading and on every range, one at a time, after a
    Mahalanobis gate.
    """

    #: Run the EKF.
    enabled: bool = True
    #: Compass heading noise the filter assumes (deg).
    heading_std_deg: PositiveFloat = 4.0
    #: Differential-drive model: estimate the compass's own offset (a mounting turned a little,
    #: a field bent indoors, what ``augbot calibrate`` measures) as a state, on top of
    #: ``estimators.heading_offset_deg``: the ranges tell the direction of travel, the model says
    #: it is the heading, and the compass is read against both.
    compass_bias: bool = True
    #: Drive the speed with the IMU's forward acceleration (off: speed is a random walk).
    use_accel: bool = True
    #: ``auto``: both models below side by side, weighted per tag by how well each predicts the
    #: ranges (see augbot.estimators.multiple_model). ``differential_drive``: heading = direction
    #: of travel, compass fused (the AlphaBot2, any robot on two wheels). ``holonomic``: constant
    #: velocity in x, y, heading left out (a pushed trolley, a person carrying the tag, a drone).
    motion_model: Literal["auto", "differential_drive", "holonomic"] = "auto"
    #: Holonomic model: 3 adds z and its velocity to the state (a drone, a tag that changes
    #: height), started from a 3D least-squares fix; 2 takes ``tag.height_m`` as known; ``auto``:
    #: 3 where the anchors determine height better than ``tag.height_std_m`` does (said at INFO).
    #: The differential-drive model is always planar.
    dimensions: Literal["auto", 2, 3] = "auto"

    @model_validator(mode="after")
    def _three_d_is_holonomic(self) -> Self:
        if self.dimensions == 3 and self.motion_model == "differential_drive":
            raise ValueError(
                "dimensions = 3 needs motion_model = 'holonomic' or 'auto' (the differential-"
                "drive model is planar)"
            )
        return self


Bank = DifferentialDriveFilters | HolonomicFilters | MultipleModelFilters
#: ``motion_model`` → the filters that implement it.
MOTION_MODELS: Final[dict[str, type[Bank]]] = {
    "auto": MultipleModelFilters,
    "differential_drive": DifferentialDriveFilters,
    "holonomic": HolonomicFilters,
}


class Ekf(Estimator):
    """The fused estimator: the configured motion model's filters; see the module docstring."""

    name = NAME
    settings_model = EkfConfig
    inputs = (UWB, IMU)
    tunable = ("gate_sigma", "heading_std_deg", "accel_noise", "angular_accel_noise")

    def __init__(self, settings: EkfConfig, common: Common) -> None:
        #: Inputs or ranges not used, by reason (``gated`` are the NLoS rejections).
        self.rejected: Counter[str] = Counter()
        compiled.say()
        model = MOTION_MODELS[settings.motion_model]
        #: The per-tag filters of the configured motion model.
        self.bank: Bank = model(settings, common, NAME, self.rejected)

    @property
    def counters(self) -> Mapping[str, int]:
        """:attr:`rejected`; with ``auto``, each model's counters too, under its name."""
        if isinstance(self.bank, MultipleModelFilters):
            return self.bank.counters
        return self.rejected

    def retune(self, settings: EkfConfig, common: Common) -> None:
        """The gate and the noise densities from now on; the filters go on."""
        self.bank.retune(settings)

    def update(self, message: Message) -> list[Estimate]:
        """Predict and correct with one message; an estimate after each UWB frame."""
        return self.bank.update(message)
