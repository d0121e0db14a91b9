"""Messages: immutable, exact JSON round-trip, schemas that accept what encode() writes."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import jsonschema
import pytest
from hypothesis import given
from hypothesis import strategies as st

from augbot import messages
from augbot.messages import (
    Anchor,
    AnchorConfig,
    AnchorRange,
    Counter,
    DecodeError,
    Diagnostics,
    Estimate,
    EstimatorSettings,
    FirmwareEstimate,
    GroundTruth,
    ImuSample,
    Point,
    Quaternion,
    Setting,
    SyncPoint,
    UwbFrame,
    Vector3,
    VelocityCommand,
)

finite = st.floats(allow_nan=False, allow_infinity=False)
stamps = st.integers(min_value=0, max_value=2**63 - 1)
ids = st.text(min_size=1, max_size=12)
points = st.builds(Point, finite, finite, finite)
vectors = st.builds(Vector3, finite, finite, finite)
ranges = st.builds(AnchorRange, ids, points, finite, st.none() | st.integers(0, 100))
firmware = st.builds(
    FirmwareEstimate, points, st.integers(0, 100), st.booleans(), st.none() | st.integers(0, 10**6)
)

STRATEGIES: dict[type[Any], st.SearchStrategy[Any]] = {
    UwbFrame: st.builds(
        UwbFrame, stamps, ids, st.lists(ranges, max_size=8).map(tuple), st.none() | firmware
    ),
    ImuSample: st.builds(
        ImuSample,
        stamps,
        ids,
        st.builds(Quaternion, finite, finite, finite, finite),
        vectors,
        vectors,
    ),
    SyncPoint: st.builds(SyncPoint, stamps, ids, st.integers(0, 100), ids, st.none() | finite),
    AnchorConfig: st.builds(
        AnchorConfig, stamps, st.lists(st.builds(Anchor, ids, points), max_size=8).map(tuple)
    ),
    Estimate: st.builds(
        Estimate,
        stamps,
        ids,
        ids,
        points,
        st.none() | st.lists(finite, min_size=9, max_size=9).map(tuple),
        st.none() | finite,
    ),
    GroundTruth: st.builds(GroundTruth, stamps, ids, finite, finite, finite),
    VelocityCommand: st.builds(VelocityCommand, stamps, finite, finite),
    Diagnostics: st.builds(
        Diagnostics,
        stamps,
        ids,
        ids,
        ids,
        st.lists(st.builds(Counter, ids, st.integers()), max_size=4).map(tuple),
    ),
    EstimatorSettings: st.builds(
        EstimatorSettings, stamps, st.lists(st.builds(Setting, ids, finite), max_size=4).map(tuple)
    ),
}


def test_every_message_type_has_a_strategy() -> None:
    assert set(STRATEGIES) == set(messages.MESSAGE_TYPES)


@pytest.mark.parametrize("kind", messages.MESSAGE_TYPES, ids=lambda k: k.__name__)
def test_json_round_trip_is_exact(kind: type[Any]) -> None:
    @given(STRATEGIES[kind])
    def check(message: Any) -> None:
        payload = messages.encode(message)
        back = messages.decode(kind, payload)
        assert back == message
        assert messages.encode(back) == payload
        assert back.stamp_ns == message.stamp_ns

    check()


@pytest.mark.parametrize("kind", messages.MESSAGE_TYPES, ids=lambda k: k.__name__)
def test_encoded_messages_validate_against_their_schema(kind: type[Any]) -> None:
    schema = messages.json_schema(kind)
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)

    @given(STRATEGIES[kind])
    def check(message: Any) -> None:
        validator.validate(json.loads(messages.encode(message)))

    check()


def test_messages_are_immutable() -> None:
    estimate = Estimate(1, "t", "least_squares", Point(1.0, 2.0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        estimate.stamp_ns = 2  # type: ignore[misc]
    assert isinstance(messages.json_schema(Estimate)["properties"]["stamp_ns"], dict)


def test_float_round_trip_keeps_every_bit() -> None:
    value = math.nextafter(0.1, 1.0)
    back = messages.decode(GroundTruth, messages.encode(GroundTruth(5, "t", value, -value, 1e-300)))
    assert (back.x, back.y, back.yaw_rad) == (value, -value, 1e-300)


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        (b'{"stamp_ns": 1, "tag_id": "t", "x": NaN, "y": 0, "yaw_rad": 0}', "GroundTruth.x"),
        (
            b'{"stamp_ns": "soon", "tag_id": "t", "x": 0, "y": 0, "yaw_rad": 0}',
            "GroundTruth.stamp_ns",
        ),
        (b'{"stamp_ns": 1, "tag_id": "t", "x": 0, "y": 0}', "GroundTruth.yaw_rad"),
        (b'{"stamp_ns": 1, "tag_id": "t", "x": 0, "y": 0, "yaw_rad": 0, "w": 1}', "GroundTruth.w"),
        (b"not json", "GroundTruth"),
    ],
)
def test_decode_names_the_bad_field(payload: bytes, field: str) -> None:
    with pytest.raises(DecodeError, match=field):
        messages.decode(GroundTruth, payload)
    # a recording's reader decodes through decoder(): the same refusal, word for word
    with pytest.raises(DecodeError) as direct:
        messages.decode(GroundTruth, payload)
    with pytest.raises(DecodeError) as through:
        messages.decoder(GroundTruth)(payload)
    assert str(through.value) == str(direct.value)


@pytest.mark.parametrize("kind", messages.MESSAGE_TYPES, ids=lambda k: k.__name__)
def test_a_decoder_gives_what_decode_gives(kind: type[Any]) -> None:
    decode = messages.decoder(kind)

    @given(STRATEGIES[kind])
    def check(message: Any) -> None:
        payload = messages.encode(message)
        assert decode(payload) == messages.decode(kind, payload) == message

    check()


def test_schema_names_map_back_to_types() -> None:
    for kind in messages.MESSAGE_TYPES:
        name = messages.schema_name(kind)
        assert name == f"augbot.{kind.__name__}"
        assert messages.type_for_schema(name) is kind
    assert messages.type_for_schema("foxglove.PoseInFrame") is None
