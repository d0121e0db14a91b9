"""Topics: each name bound to the one record type published on it.

The fixed set (``/uwb``, ``/imu``, ...) and the per-estimator ``/estimate/<name>`` topics; every
part declares the topics it publishes or reads with these, and recordings find the type of each
channel here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final, Generic, TypeVar

from augbot.messages import (
    AnchorConfig,
    Diagnostics,
    Estimate,
    EstimatorSettings,
    GroundTruth,
    ImuSample,
    SyncPoint,
    UwbFrame,
    VelocityCommand,
)

M = TypeVar("M")


@dataclass(frozen=True, slots=True)
class Topic(Generic[M]):
    """A topic name bound to the one record type published on it."""

    name: str
    kind: type[M]


#: One UWB epoch of a tag: its ranges, and the firmware's own fix when it gives one.
UWB: Final = Topic("/uwb", UwbFrame)
#: The IMU's orientation, turn rate and acceleration.
IMU: Final = Topic("/imu", ImuSample)
#: A control point passed (the IR obstacle sensor saw its box).
SYNC_POINT: Final = Topic("/sync_point", SyncPoint)
#: The true pose (simulator, motion capture); never an estimator's input.
GROUND_TRUTH: Final = Topic("/ground_truth", GroundTruth)
#: The anchor layout in force, each time it changes.
ANCHOR_CONFIG: Final = Topic("/anchor_config", AnchorConfig)
#: Requests to change the anchors (from MQTT, say); a simulator answers on /anchor_config.
ANCHOR_CONFIG_SET: Final = Topic("/anchor_config/set", AnchorConfig)
#: Estimator settings changed while running: what each estimator took, and when (replayed).
ESTIMATOR_CONFIG: Final = Topic("/estimator_config", EstimatorSettings)
#: Requests to change them (the live view's parameters); each estimator answers on the above.
ESTIMATOR_CONFIG_SET: Final = Topic("/estimator_config/set", EstimatorSettings)
#: The drive's velocity command.
CMD_VEL: Final = Topic("/cmd_vel", VelocityCommand)
#: Each part's counters by reason: every 10 s of data, when its state changes, and at its end.
DIAGNOSTICS: Final = Topic("/diagnostics", Diagnostics)
ESTIMATE_PREFIX: Final = "/estimate/"

#: Topics a sensor source produces, and the settings changed during a run: what a replay needs
#: (it feeds exactly these back).
SENSOR_TOPICS: Final[tuple[Topic[Any], ...]] = (
    UWB,
    IMU,
    SYNC_POINT,
    GROUND_TRUTH,
    ANCHOR_CONFIG,
    ESTIMATOR_CONFIG,
)
FIXED_TOPICS: Final[tuple[Topic[Any], ...]] = (
    *SENSOR_TOPICS,
    ANCHOR_CONFIG_SET,
    ESTIMATOR_CONFIG_SET,
    CMD_VEL,
    DIAGNOSTICS,
)


def estimate_topic(estimator: str) -> Topic[Estimate]:
    """The topic an estimator publishes on: ``/estimate/<estimator>``."""
    return Topic(ESTIMATE_PREFIX + estimator, Estimate)


def topic_for(name: str) -> Topic[Any] | None:
    """The typed topic for a name, or None when augbot defines no such topic."""
    for topic in FIXED_TOPICS:
        if topic.name == name:
            return topic
    if name.startswith(ESTIMATE_PREFIX) and len(name) > len(ESTIMATE_PREFIX):
        return estimate_topic(name.removeprefix(ESTIMATE_PREFIX))
    return None
