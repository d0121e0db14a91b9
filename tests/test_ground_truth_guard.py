"""No estimator reads the ground truth it is scored against: none of the registered ones
declares it, and the assembly refuses one that does."""

from __future__ import annotations

from collections import Counter
from typing import Any

import pytest

from augbot import runtime
from augbot.config import Config
from augbot.core.parts import Entry
from augbot.errors import AugbotError
from augbot.estimators import ESTIMATORS, Estimator
from augbot.estimators.least_squares import LeastSquaresConfig
from augbot.messages import Estimate, Message, Point
from augbot.runtime.assembly import ESTIMATOR_INPUTS, REFERENCE_ONLY
from augbot.topics import GROUND_TRUTH, UWB


def test_no_registered_estimator_declares_the_ground_truth_as_an_input() -> None:
    assert GROUND_TRUTH.name in REFERENCE_ONLY
    assert not REFERENCE_ONLY & {t.name for t in ESTIMATOR_INPUTS}
    for name, entry in ESTIMATORS.items():
        declared = {t.name for t in entry.load().inputs}
        assert not declared & REFERENCE_ONLY, name


class Peeking(Estimator):
    """An estimator that would answer with the truth itself."""

    settings_model = LeastSquaresConfig
    name = "peeking"
    inputs = (UWB, GROUND_TRUTH)

    def __init__(self, settings: Any, common: Any) -> None:
        self.rejected = Counter()

    def update(self, message: Message) -> list[Estimate]:
        if message.__class__.__name__ == "GroundTruth":
            return [Estimate(message.stamp_ns, "tag0", self.name, Point(0.0, 0.0))]
        return []


def test_the_assembly_refuses_an_estimator_that_declares_the_ground_truth(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    registry = dict(ESTIMATORS)
    registry["peeking"] = Entry(f"{__name__}:Peeking", "estimators.least_squares")
    monkeypatch.setattr("augbot.runtime.assembly.ESTIMATORS", registry)
    monkeypatch.setattr("augbot.estimators.ESTIMATORS", registry)
    options = runtime.Options(mode="sim", duration_s=1.0, progress=False)
    with pytest.raises(AugbotError, match="estimator:peeking declares /ground_truth as an input"):
        runtime.build_graph(Config(), options)
