"""``decawave``: the DWM1001 firmware's own position estimate, passed through per tag."""

from __future__ import annotations

from collections import Counter

from pydantic import Field

from augbot.core.settings import EstimatorSettings
from augbot.estimators import Common, Estimator
from augbot.messages import Estimate, Message, UwbFrame
from augbot.topics import UWB

NAME = "decawave"


class DecawaveConfig(EstimatorSettings):
    """``decawave``: the DWM1001 firmware's own position, passed through."""

    #: Publish the DWM1001 firmware's own fix.
    enabled: bool = True
    #: Firmware fixes with a lower quality factor are not passed on.
    min_quality: int = Field(default=0, ge=0, le=100)


class Decawave(Estimator):
    """Publishes each frame's firmware fix when it is valid and good enough."""

    settings_model = DecawaveConfig

    name = NAME
    inputs = (UWB,)
    tunable = ("min_quality",)

    def __init__(self, settings: DecawaveConfig, common: Common) -> None:
        self.min_quality = settings.min_quality
        #: Frames that gave no estimate, by reason.
        self.rejected: Counter[str] = Counter()

    def retune(self, settings: DecawaveConfig, common: Common) -> None:
        """The quality a fix needs, from now on."""
        self.min_quality = settings.min_quality

    def update(self, message: Message) -> list[Estimate]:
        """The firmware's fix of a UWB frame, if it has a usable one."""
        if not isinstance(message, UwbFrame):
            return []
        firmware = message.firmware
        if firmware is None:
            self.rejected["no_firmware_estimate"] += 1
            return []
        if not firmware.valid:
            self.rejected["invalid"] += 1
            return []
        if firmware.quality is None:
            if self.min_quality > 0:
                self.rejected["quality_unknown"] += 1
                return []
        elif firmware.quality < self.min_quality:
            self.rejected["low_quality"] += 1
            return []
        # the anchors the firmware ranged to; its own geometry figure is the quality factor
        anchors = tuple(r.anchor_id for r in message.ranges)
        return [
            Estimate(message.stamp_ns, message.tag_id, NAME, firmware.position, anchors=anchors)
        ]
