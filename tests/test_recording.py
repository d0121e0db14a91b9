"""Recordings: write → read back → equal, for every message type; broken files read safely."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from augbot import messages
from augbot.codecs.dwm1001 import plausible_frame
from augbot.errors import RecordingError, UnwritableMessageError
from augbot.messages import Estimate, GroundTruth, Point, UwbFrame
from augbot.recording import RecordingReader, RecordingWriter, recording_to
from augbot.topics import GROUND_TRUTH
from tests.test_messages import STRATEGIES

TOPIC_OF = {
    messages.UwbFrame: "/uwb",
    messages.ImuSample: "/imu",
    messages.SyncPoint: "/sync_point",
    messages.AnchorConfig: "/anchor_config",
    messages.Estimate: "/estimate/least_squares",
    messages.GroundTruth: "/ground_truth",
    messages.VelocityCommand: "/cmd_vel",
    messages.Diagnostics: "/diagnostics",
    messages.EstimatorSettings: "/estimator_config",
}


#: (writer, reader) storage backends: augbot's own MCAP code against the ``mcap`` package's, both
#: ways, and each against itself.
STORAGES = [("augbot", "augbot"), ("augbot", "mcap"), ("mcap", "augbot"), ("mcap", "mcap")]
BACKENDS = pytest.mark.parametrize(("write_with", "read_with"), STORAGES)


@BACKENDS
@settings(
    max_examples=25, suppress_health_check=[HealthCheck.function_scoped_fixture], deadline=None
)
@given(batch=st.lists(st.one_of(*STRATEGIES.values()), min_size=1, max_size=30))
def test_round_trip_every_type_in_write_order(
    tmp_path: Path, batch: list[Any], write_with: str, read_with: str
) -> None:
    path = tmp_path / "rt.mcap"
    with RecordingWriter(path, storage=write_with) as writer:
        for message in batch:
            writer.write(TOPIC_OF[type(message)], message)
    reader = RecordingReader(path, storage=read_with)
    back = [(item.topic, item.message) for item in reader.messages()]
    # every message comes back, a UWB frame held to the DWM1001's limits as the serial codec
    # holds a line (what goes beyond them is dropped and counted)
    expected = [(TOPIC_OF[type(m)], plausible_frame(m)[0] if isinstance(m, UwbFrame) else m)
                for m in batch]  # fmt: skip
    assert back == [(topic, m) for topic, m in expected if m is not None]
    refused = sum(plausible_frame(m)[1] for m in batch if isinstance(m, UwbFrame))
    assert sum(reader.implausible.values()) == refused
    assert not reader.truncated


def test_file_is_indexed_with_json_schemas(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with RecordingWriter(path) as writer:
        for i in range(10):
            writer.write("/ground_truth", GroundTruth(i * 1000, "t", float(i), 0.0, 0.0))
        writer.write("/estimate/least_squares", Estimate(5000, "t", "least_squares", Point(1, 2)))
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.message_count == 11
        assert len(summary.chunk_indexes) >= 1
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {"augbot.GroundTruth", "augbot.Estimate"}
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        assert json.loads(schemas["augbot.Estimate"].data)["title"] == "augbot.Estimate"
        channels = {c.topic: c for c in summary.channels.values()}
        assert channels["/ground_truth"].message_encoding == "json"
        times = [m.log_time for _, _, m in reader.iter_messages(topics=["/ground_truth"])]
        assert times == [i * 1000 for i in range(10)]
    assert RecordingReader(path).span_s() == pytest.approx(9e-6)


@BACKENDS
def test_truncated_file_yields_what_was_flushed(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, write_with: str, read_with: str
) -> None:
    path = tmp_path / "cut.mcap"
    writer = RecordingWriter(path, storage=write_with)
    for i in range(100):
        writer.write("/ground_truth", GroundTruth(i, "t", float(i), 0.0, 0.0))
    writer.flush()
    for i in range(100, 150):
        writer.write("/ground_truth", GroundTruth(i, "t", float(i), 0.0, 0.0))
    writer.flush()
    size = path.stat().st_size
    writer.close()
    # as if power was lost mid-way through the next chunk
    data = path.read_bytes()[: size + 7]
    path.write_bytes(data)
    reader = RecordingReader(path, storage=read_with)
    with caplog.at_level(logging.WARNING):
        stamps = [item.message.stamp_ns for item in reader.messages()]
    assert stamps == list(range(150))
    assert reader.truncated
    assert "truncated" in caplog.text
    assert reader.span_s() is None


@BACKENDS
def test_cut_inside_a_chunk_keeps_the_earlier_chunks(
    tmp_path: Path, write_with: str, read_with: str
) -> None:
    path = tmp_path / "cut2.mcap"
    writer = RecordingWriter(path, storage=write_with)
    for i in range(40):
        writer.write("/ground_truth", GroundTruth(i, "t", float(i), 0.0, 0.0))
    writer.flush()
    good = path.stat().st_size
    for i in range(40, 80):
        writer.write("/ground_truth", GroundTruth(i, "t", float(i), 0.0, 0.0))
    writer.flush()
    end = path.stat().st_size
    writer.close()
    assert end > good + 40
    path.write_bytes(path.read_bytes()[: good + 40])  # inside the second chunk
    reader = RecordingReader(path, storage=read_with)
    assert [item.message.stamp_ns for item in reader.messages()] == list(range(40))
    assert reader.truncated


def test_bad_payloads_are_skipped_counted_and_named(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "bad.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema(
            "augbot.GroundTruth", "jsonschema", messages.json_schema_bytes(GroundTruth)
        )
        channel = writer.register_channel("/ground_truth", "json", schema)
        foreign = writer.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        other = writer.register_channel("/pose", "json", foreign)
        good = messages.encode(GroundTruth(1, "t", 1.0, 2.0, 0.0))
        writer.add_message(channel, 1, good, 1)
        writer.add_message(channel, 2, b'{"stamp_ns": 2, "x": "far"}', 2)
        writer.add_message(other, 3, b"{}", 3)
        writer.add_message(channel, 4, messages.encode(GroundTruth(4, "t", 4.0, 2.0, 0.0)), 4)
        writer.finish()
    reader = RecordingReader(path)
    with caplog.at_level(logging.WARNING):
        got = [item.message.stamp_ns for item in reader.messages()]
    assert got == [1, 4]
    assert reader.bad_messages == {"/ground_truth": 1}
    assert "/ground_truth" in caplog.text


def test_not_an_mcap_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("hello")
    with pytest.raises(RecordingError, match=r"notes\.txt: not an MCAP file"):
        RecordingReader(path)
    with pytest.raises(RecordingError, match="cannot open"):
        RecordingReader(tmp_path / "missing.mcap")


def test_unwritable_path_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="cannot create recording"):
        RecordingWriter(tmp_path / "no" / "such" / "dir.mcap")


def test_topics_filter(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    with RecordingWriter(path) as writer:
        writer.write("/ground_truth", GroundTruth(1, "t", 1.0, 2.0, 0.0))
        writer.write("/estimate/x", Estimate(2, "t", "x", Point(1, 2)))
    only = [item.topic for item in RecordingReader(path).messages({GROUND_TRUTH.name})]
    assert only == ["/ground_truth"]


def test_files_pass_the_mcap_readers_crc_and_index_checks(tmp_path: Path) -> None:
    path = tmp_path / "crc.mcap"
    with RecordingWriter(path, chunk_size=2048) as writer:  # many chunks
        writer.add_metadata("augbot.run", {"mode": "sim", "seed": "3"})
        for i in range(500):
            writer.write("/ground_truth", GroundTruth(i * 10, "t", float(i), 0.0, 0.0))
            if i % 5 == 0:
                writer.write("/estimate/ekf", Estimate(i * 10, "t", "ekf", Point(i, 0)))
    with path.open("rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        assert len(summary.chunk_indexes) > 5
        assert summary.statistics.message_count == 600
        assert summary.statistics.channel_message_counts == {1: 500, 2: 100}
        assert summary.statistics.metadata_count == 1
        assert (summary.statistics.message_start_time, summary.statistics.message_end_time) == (
            0,
            4990,
        )
        ekf = [m.log_time for _, _, m in reader.iter_messages(topics=["/estimate/ekf"])]
        assert ekf == [i * 10 for i in range(0, 500, 5)]
        everything = [m.log_time for _, _, m in reader.iter_messages(log_time_order=True)]
        assert everything == sorted(everything) and len(everything) == 600
        [metadata] = list(reader.iter_metadata())
        assert (metadata.name, metadata.metadata) == ("augbot.run", {"mode": "sim", "seed": "3"})
    with path.open("rb") as stream:
        records = list(StreamReader(stream, validate_crcs=True).records)
    assert sum(isinstance(r, Message) for r in records) == 600
    reader2 = RecordingReader(path)
    assert reader2.run_metadata() == {"mode": "sim", "seed": "3"}


def three_chunks(path: Path) -> Path:
    """A recording of 30 ground-truth samples in three chunks of 10."""
    writer = RecordingWriter(path)
    for i in range(30):
        writer.write("/ground_truth", GroundTruth(i, "t", float(i), 0.0, 0.0))
        if i % 10 == 9:
            writer.flush()
    writer.close()
    return path


def test_a_corrupt_chunk_is_skipped_and_reading_goes_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = three_chunks(tmp_path / "flip.mcap")
    data = bytearray(path.read_bytes())
    # flip a byte inside the second chunk's compressed payload
    second = data.find(b"\x06", data.find(b"zstd") + 100)
    index = data.find(b"zstd", second) + 20
    data[index] ^= 0xFF
    path.write_bytes(bytes(data))
    reader = RecordingReader(path)
    with caplog.at_level(logging.WARNING):
        stamps = [item.message.stamp_ns for item in reader.messages()]
    assert reader.corrupt_chunks == 1
    assert "corrupt chunk" in caplog.text
    assert stamps == list(range(10)) + list(range(20, 30))


def test_a_chunk_claiming_a_terabyte_is_skipped_and_counted_not_a_memory_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: a chunk header claiming 2^40 bytes made replay and eval die with MemoryError;
    over the reader's ceiling, it is skipped unread and counted."""
    import struct  # noqa: PLC0415

    from augbot.cli import main  # noqa: PLC0415

    path = three_chunks(tmp_path / "huge.mcap")
    data = bytearray(path.read_bytes())
    second = data.find(b"zstd", data.find(b"zstd") + 4)  # the second chunk's compression
    struct.pack_into("<Q", data, second - 16, 2**40)  # its uncompressed size
    path.write_bytes(bytes(data))
    reader = RecordingReader(path)
    stamps = [item.message.stamp_ns for item in reader.messages()]
    assert (reader.corrupt_chunks, reader.skipped) == (0, 1)
    assert stamps == list(range(10)) + list(range(20, 30))
    assert main(["info", str(path)]) == 0
    captured = capsys.readouterr()
    assert "MemoryError" not in captured.err
    assert "bytes skipped unread" in captured.out


def test_the_fast_reader_agrees_with_the_mcap_package(tmp_path: Path) -> None:
    path = tmp_path / "agree.mcap"
    with RecordingWriter(path, chunk_size=4096) as writer:
        for i in range(400):
            writer.write("/ground_truth", GroundTruth(i * 7, "t", i / 3, -i / 7, 0.1))
            writer.write("/estimate/x", Estimate(i * 7, "t", "x", Point(i, 2)))
    ours = [
        (item.topic, item.log_time_ns, messages.encode(item.message))
        for item in RecordingReader(path).messages()
    ]
    with path.open("rb") as stream:
        theirs = [
            (c.topic, m.log_time, m.data)
            for _, c, m in make_reader(stream).iter_messages(log_time_order=False)
        ]
    assert ours == theirs


@pytest.mark.parametrize("storage", ["augbot", "mcap"])
@pytest.mark.parametrize("stamp", [2**64, -1])
def test_a_stamp_out_of_range_is_a_clear_error_and_the_file_stays_good(
    tmp_path: Path, storage: str, stamp: int
) -> None:
    """Before: a raw struct.error, with the chunk index already holding the message."""
    path = tmp_path / "range.mcap"
    with RecordingWriter(path, storage=storage) as writer:
        writer.write(GROUND_TRUTH.name, GroundTruth(1, "t", 0.0, 0.0, 0.0))
        with pytest.raises(UnwritableMessageError, match=rf"/ground_truth: .*{stamp} ns"):
            writer.write(GROUND_TRUTH.name, GroundTruth(stamp, "t", 1.0, 0.0, 0.0))
        writer.write(GROUND_TRUTH.name, GroundTruth(3, "t", 2.0, 0.0, 0.0))
    reader = RecordingReader(path)
    assert [i.message.stamp_ns for i in reader.messages()] == [1, 3]
    assert not reader.truncated
    with path.open("rb") as stream:  # the mcap package agrees: indexed, CRCs good
        summary = make_reader(stream, validate_crcs=True).get_summary()
        assert summary is not None and summary.statistics.message_count == 2


def test_a_failed_import_leaves_no_file_that_looks_valid(tmp_path: Path) -> None:
    path = tmp_path / "import.mcap"

    def failing_import() -> None:
        with recording_to(path) as writer:
            writer.write(GROUND_TRUTH.name, GroundTruth(1, "t", 0.0, 0.0, 0.0))
            writer.write(GROUND_TRUTH.name, GroundTruth(2**70, "t", 0.0, 0.0, 0.0))

    with pytest.raises(UnwritableMessageError):
        failing_import()
    assert list(tmp_path.iterdir()) == []  # neither the file nor its .partial
    with recording_to(path) as writer:
        writer.write(GROUND_TRUTH.name, GroundTruth(1, "t", 0.0, 0.0, 0.0))
    assert [p.name for p in tmp_path.iterdir()] == ["import.mcap"]
    assert RecordingReader(path).topic_counts() == {GROUND_TRUTH.name: 1}


@pytest.mark.parametrize("process", [False, True], ids=["inline", "own-process"])
def test_the_recorder_counts_an_unwritable_message_and_records_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, process: bool
) -> None:
    from augbot.core.bus import Bus, Overflow  # noqa: PLC0415
    from augbot.sinks.recorder import Recorder  # noqa: PLC0415

    path = tmp_path / "live.mcap"

    async def scenario() -> Recorder:
        bus = Bus()
        publisher = bus.publisher(GROUND_TRUTH, name="test")
        subscription = bus.subscribe("*", policy=Overflow.BLOCK, name="sink:mcap")
        bus.start()
        recorder = Recorder(path, clock=None, process=process)
        async with recorder:
            task = asyncio.create_task(recorder.run(subscription))
            with publisher:
                for stamp in (1, 2**64 + 5, 3, 4):
                    await publisher.publish(GROUND_TRUTH, GroundTruth(stamp, "t", 0.0, 0.0, 0.0))
            await task
        return recorder

    recorder = asyncio.run(scenario())
    assert recorder.failure is None
    assert recorder.counters == {"written": 3, "rejected:/ground_truth": 1}
    assert "recording goes on" in caplog.text and str(2**64 + 5) in caplog.text
    assert [i.message.stamp_ns for i in RecordingReader(path).messages()] == [1, 3, 4]
