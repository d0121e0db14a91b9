"""Crafted and damaged recordings: read in bounded memory, every loss counted, never a traceback.

A real recording (a 30 s simulation, several chunks) is cut at every record boundary, has a bit
flipped in every kind of record, and is made into the bombs of issue 24: a chunk of a million
tiny records, a record claiming 1.5 GiB, a chunk holding one 255 MB message, a gigabyte of
zeros between two chunks, and a UWB range of 1e308. Each is replayed, evaluated and recovered
(exit 0 or 2, no traceback, at most 500 MB), and what was lost is counted.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

import pytest
import zstandard

from augbot import messages
from augbot.cli import main
from augbot.messages import UwbFrame
from augbot.recording import RecordingReader
from augbot.recording.mcap_format import (
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_MESSAGE,
)
from augbot.recording.mcap_reader import (
    MAX_RECORD_BYTES,
    ChannelRecord,
    CorruptChunk,
    MessageRecord,
    read_records,
)
from augbot.recording.mcap_writer import McapWriter
from augbot.recording.recover import recover
from augbot.topics import topic_for
from tests.conftest import REPO, copy_recording

#: At most this much memory for any command on any crafted file (issue 24).
MAX_RSS_KB = 500 * 1024


class Span(NamedTuple):
    """One top-level record of a file: its opcode and where it lies."""

    opcode: int
    start: int
    end: int


def spans(data: bytes) -> list[Span]:
    """Every top-level record of ``data``, the footer included."""
    out = []
    position = len(MAGIC)
    while position + 9 <= len(data) - len(MAGIC):
        opcode, length = struct.unpack_from("<BQ", data, position)
        out.append(Span(opcode, position, position + 9 + length))
        position += 9 + length
        if opcode == OP_FOOTER:
            break
    return out


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12 s simulation's recording, rewritten in chunks of 32 KiB (a dozen of them)."""
    folder = tmp_path_factory.mktemp("crafted")
    run = folder / "run.mcap"
    assert main(["run", "--mode", "sim", "--duration", "12", "--speed", "max", "--seed", "4",
                 "--record", str(run), "--no-progress"]) == 0  # fmt: skip
    path = folder / "base.mcap"
    copy_recording(run, path, lambda topic, m: m, chunk_size=32 * 1024)
    return path


def augbot_messages(path: Path) -> int:
    return sum(1 for _ in RecordingReader(path).messages())


def chunk_messages(data: bytes, chunk: Span, channels: set[int]) -> int:
    """How many messages on ``channels`` the chunk holds."""
    body = data[chunk.start + 9 : chunk.end]
    _, _, size, _ = struct.unpack_from("<QQQI", body, 0)
    (name,) = struct.unpack_from("<I", body, 28)
    compressed = body[28 + 4 + name + 8 :]
    raw = zstandard.ZstdDecompressor().decompress(compressed, max_output_size=size)
    count, position = 0, 0
    while position < len(raw):
        opcode, length = struct.unpack_from("<BQ", raw, position)
        if opcode == OP_MESSAGE and struct.unpack_from("<H", raw, position + 9)[0] in channels:
            count += 1
        position += 9 + length
    return count


def augbot_channels(path: Path) -> set[int]:
    with path.open("rb") as stream:
        return {
            r.id
            for r in read_records(stream)
            if isinstance(r, ChannelRecord) and topic_for(r.topic) is not None
        }


def test_the_base_recording_has_several_chunks(base: Path) -> None:
    kinds = Counter(s.opcode for s in spans(base.read_bytes()))
    assert kinds[OP_CHUNK] >= 3


def test_every_cut_at_a_record_boundary_keeps_what_precedes_it(base: Path, tmp_path: Path) -> None:
    """Cut at the start of every record of the data section (and inside each chunk): the
    messages of the chunks before the cut are read, and the cut is said; ``recover`` keeps them
    too."""
    data = base.read_bytes()
    total = augbot_messages(base)
    channels = augbot_channels(base)
    cut_path = tmp_path / "cut.mcap"
    kept_before = 0
    for span in spans(data):
        cuts = (span.start, (span.start + span.end) // 2) if span.opcode == OP_CHUNK else (
            span.start,)  # fmt: skip
        for cut in cuts:
            cut_path.write_bytes(data[:cut])
            reader = RecordingReader(cut_path)
            kept = sum(1 for _ in reader.messages())
            assert reader.truncated
            assert kept == kept_before, (span, cut)
            if span.opcode == OP_CHUNK:
                result = recover(cut_path, tmp_path / "recovered.mcap")
                (tmp_path / "recovered.mcap").unlink()
                assert result.cut and result.messages >= kept
        if span.opcode == OP_CHUNK:
            kept_before += chunk_messages(data, span, channels)
        if span.opcode == OP_DATA_END:
            break
    assert kept_before == total


def test_a_bit_flipped_in_any_record_loses_that_record_s_messages_only(
    base: Path, tmp_path: Path
) -> None:
    """The first chunk holds every channel's first definition: its loss costs its own messages,
    the summary's copies serving the rest."""
    data = base.read_bytes()
    total = augbot_messages(base)
    channels = augbot_channels(base)
    flipped = tmp_path / "flipped.mcap"
    seen: set[int] = set()
    for span in spans(data):
        if span.end - span.start < 10:
            continue
        first_of_kind = span.opcode not in seen
        seen.add(span.opcode)
        if not first_of_kind and span.opcode != OP_CHUNK:
            continue
        damaged = bytearray(data)
        damaged[(span.start + 9 + span.end) // 2] ^= 0x10
        flipped.write_bytes(bytes(damaged))
        reader = RecordingReader(flipped)
        kept = sum(1 for _ in reader.messages())
        lost = chunk_messages(data, span, channels) if span.opcode == OP_CHUNK else 0
        assert kept == total - lost, span
        assert reader.corrupt_chunks == (span.opcode == OP_CHUNK)
        assert main(["info", str(flipped)]) == 0
        assert recover(flipped, tmp_path / f"{span.start}.mcap").messages >= kept
    assert {OP_CHUNK, OP_CHANNEL} & seen == {OP_CHUNK, OP_CHANNEL}  # the summary's channels too


def chunk(records: bytes, compression: str = "zstd") -> bytes:
    """A chunk record holding ``records``."""
    data = zstandard.ZstdCompressor().compress(records) if compression else records
    name = compression.encode()
    body = (
        struct.pack("<QQQI", 0, 2, len(records), zlib.crc32(records))
        + struct.pack("<I", len(name)) + name
        + struct.pack("<Q", len(data)) + data
    )  # fmt: skip
    return struct.pack("<BQ", OP_CHUNK, len(body)) + body


def message(channel: int, stamp: int, data: bytes = b"") -> bytes:
    return struct.pack("<BQHIQQ", OP_MESSAGE, 22 + len(data), channel, stamp, stamp, stamp) + data


DATA_END = struct.pack("<BQI", OP_DATA_END, 4, 0)


def test_a_chunk_damaged_part_way_gives_the_records_before_the_damage(tmp_path: Path) -> None:
    """Streamed, not listed: a chunk whose fourth record runs past its end still gives the first
    three, then says what happened (before: the whole chunk was lost)."""
    records = b"".join(message(1, k, b"{}") for k in range(3)) + struct.pack("<BQ", OP_MESSAGE, 99)
    path = tmp_path / "part.mcap"
    path.write_bytes(MAGIC + chunk(records) + DATA_END)
    with path.open("rb") as stream:
        got = list(read_records(stream))
    assert [r.log_time for r in got if isinstance(r, MessageRecord)] == [0, 1, 2]
    (damage,) = [r for r in got if isinstance(r, CorruptChunk)]
    assert "runs past the end of its chunk" in damage.reason


def rss_and_codes(path: Path, out: Path) -> tuple[int, list[int], str]:
    """``replay``, ``eval``, ``info`` and ``recover`` of ``path`` in one fresh interpreter: its
    peak RSS (KB), their exit codes, and everything it printed to stderr."""
    script = f"""
import resource, sys
from augbot import messages
from augbot.cli import main
codes = [
    main(["replay", {str(path)!r}, "--speed", "max", "--no-progress", "--record", {str(out)!r}]),
    main(["eval", {str(path)!r}, "--json"]),
    main(["info", {str(path)!r}]),
    main(["recover", {str(path)!r}, "--out", {str(out) + ".recovered"!r}]),
]
print("RESULT", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, *codes)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          cwd=REPO, timeout=300, check=False)  # fmt: skip
    line = next(x for x in done.stdout.splitlines() if x.startswith("RESULT"))
    rss, *codes = (int(v) for v in line.split()[1:])
    return rss, codes, done.stderr


def crafted(base: Path, folder: Path) -> dict[str, Path]:
    """Issue 24's bombs, each made from ``base``."""
    data = base.read_bytes()
    layout = spans(data)
    first_chunk = next(s for s in layout if s.opcode == OP_CHUNK)
    out: dict[str, Path] = {}

    # a million tiny records in one honest chunk (31 MB decompressed, a few KB on disk)
    tiny = b"".join(message(999, k) for k in range(1_000_000))
    out["tiny_records"] = folder / "tiny.mcap"
    out["tiny_records"].write_bytes(data[: first_chunk.end] + chunk(tiny) + data[first_chunk.end :])

    # a top-level record declaring 1.5 GiB, present on disk (sparse), before the data
    huge = folder / "huge_record.mcap"
    length = 3 * 2**29
    with huge.open("wb") as f:
        f.write(data[: first_chunk.end] + struct.pack("<BQ", OP_MESSAGE, length))
        f.truncate(f.tell() + length)
        f.seek(0, 2)
        f.write(data[first_chunk.end :])
    out["record_of_1.5_GiB"] = huge

    # one valid 255 MB message, its chunk compressed to a few KB (written in pieces)
    big = folder / "big_message.mcap"
    size = 255 * 2**20
    raw_head = struct.pack("<BQHIQQ", OP_MESSAGE, 22 + size - 31, 999, 0, 0, 0)
    compressor = zstandard.ZstdCompressor().compressobj()
    pieces = [compressor.compress(raw_head)]
    crc = zlib.crc32(raw_head)
    block = b" " * 2**20
    left = size - len(raw_head)
    while left:
        piece = block[: min(left, len(block))]
        crc = zlib.crc32(piece, crc)
        pieces.append(compressor.compress(piece))
        left -= len(piece)
    pieces.append(compressor.flush())
    compressed = b"".join(pieces)
    body = (
        struct.pack("<QQQI", 0, 0, size, crc) + struct.pack("<I", 4) + b"zstd"
        + struct.pack("<Q", len(compressed)) + compressed
    )  # fmt: skip
    big.write_bytes(
        data[: first_chunk.end] + struct.pack("<BQ", OP_CHUNK, len(body)) + body
        + data[first_chunk.end :]
    )  # fmt: skip
    out["message_of_255_MB"] = big

    # a gigabyte of zeros between the first chunk and the rest (sparse)
    zeros = folder / "zeros.mcap"
    with zeros.open("wb") as f:
        f.write(data[: first_chunk.end])
        f.truncate(f.tell() + 2**30)
        f.seek(0, 2)
        f.write(data[first_chunk.end :])
    out["1_GiB_of_zeros"] = zeros

    # a UWB frame with a range of 1e308 among the real ones
    def far(topic: str, m: object) -> object:
        if isinstance(m, UwbFrame) and m.ranges and m.stamp_ns // 100_000_000 == 50:
            first = m.ranges[0]
            return UwbFrame(m.stamp_ns, m.tag_id, (type(first)(first.anchor_id, first.position,
                            1e308, first.quality), *m.ranges[1:]), m.firmware)  # fmt: skip
        return m

    out["range_of_1e308"] = folder / "far.mcap"
    copy_recording(base, out["range_of_1e308"], far)
    return out


@pytest.mark.timeout(300)  # 35-65 s beside the rest of the suite on 2 cores
def test_every_crafted_recording_replays_evaluates_and_recovers_within_500_mb(
    base: Path, tmp_path: Path
) -> None:
    files = crafted(base, tmp_path)
    total = augbot_messages(base)
    with ThreadPoolExecutor(2) as pool:
        results = dict(zip(files, pool.map(
            lambda item: rss_and_codes(item[1], tmp_path / f"{item[0]}.replayed.mcap"),
            files.items(),
        ), strict=True))  # fmt: skip
    for name, (rss, codes, err) in results.items():
        assert "Traceback" not in err, (name, err[-3000:])
        assert all(code in (0, 2) for code in codes), (name, codes, err[-2000:])
        assert codes[0] == 0 and codes[3] == 0, (name, codes, err[-2000:])  # replay, recover
        assert rss < MAX_RSS_KB, (name, rss)

    # what each kept, and that it said what it did not keep
    for name in ("tiny_records", "record_of_1.5_GiB", "message_of_255_MB", "1_GiB_of_zeros"):
        reader = RecordingReader(files[name])
        assert sum(1 for _ in reader.messages()) == total, name
        assert reader.skipped == (0 if name == "tiny_records" else 1), name
    assert "a record of 1610612736 bytes, over the" in results["record_of_1.5_GiB"][2]
    assert "garbage between records" in results["1_GiB_of_zeros"][2]
    far = RecordingReader(files["range_of_1e308"])
    assert sum(1 for _ in far.messages()) == total
    assert far.implausible == {"/uwb": 1}
    assert "dropped 1 implausible range" in results["range_of_1e308"][2]
    info = json.loads(_info_json(files["range_of_1e308"]))
    assert info["implausible"] == {"/uwb": 1}


def _info_json(path: Path) -> str:
    done = subprocess.run([sys.executable, "-m", "augbot", "info", str(path), "--json"],
                          capture_output=True, text=True, cwd=REPO, check=True)  # fmt: skip
    return done.stdout


def test_the_ceiling_is_the_reader_s_default() -> None:
    assert 2**20 < MAX_RECORD_BYTES <= 2**27


def test_a_stamp_no_clock_gives_is_refused_and_counted(base: Path, tmp_path: Path) -> None:
    """A /uwb frame stamped 10^30 ns (its log time ordinary) is refused as it is read, counted
    ``implausible``, and the replay goes on (before: its estimates could not be recorded)."""
    reader = RecordingReader(base)
    kept = list(reader.messages())
    crafted = tmp_path / "stamp.mcap"
    with crafted.open("wb") as out:
        writer = McapWriter(out, profile="", library="test")
        channels: dict[str, int] = {}
        for k, item in enumerate(kept):
            kind = type(item.message)
            if item.topic not in channels:
                schema = writer.register_schema(messages.schema_name(kind), "jsonschema",
                                                messages.json_schema_bytes(kind))  # fmt: skip
                channels[item.topic] = writer.register_channel(item.topic, "json", schema)
            data = messages.encode(item.message)
            if item.topic == "/uwb" and k == 200:
                data = data.replace(b'"stamp_ns":%d' % item.message.stamp_ns, b'"stamp_ns":' +
                                    str(10**30).encode(), 1)  # fmt: skip
                assert str(10**30).encode() in data
            writer.add_message(channels[item.topic], item.log_time_ns, data, item.log_time_ns)
        writer.finish()
    again = RecordingReader(crafted)
    assert sum(1 for _ in again.messages()) == len(kept) - 1
    assert again.implausible == {"/uwb": 1}
    replayed = tmp_path / "replayed.mcap"
    assert main(["replay", str(crafted), "--record", str(replayed), "--no-progress"]) == 0
