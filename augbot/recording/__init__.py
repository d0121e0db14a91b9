"""Recordings: typed bus messages in MCAP files, and the MCAP format code behind them.

:mod:`augbot.recording.files` has :class:`RecordingWriter` and :class:`RecordingReader` (augbot's
messages, their JSON Schemas, run metadata); :mod:`augbot.recording.storage` is the seam below
them, with augbot's own MCAP writer and reader (:mod:`.mcap_writer`, :mod:`.mcap_reader`) and the
``mcap`` package's behind it; :mod:`augbot.recording.foxglove` derives Foxglove's well-known
schemas for its 3D panel.
"""

from augbot.recording.files import (
    RUN_METADATA,
    Recorded,
    RecordingReader,
    RecordingWriter,
    recording_to,
)

__all__ = ["RUN_METADATA", "Recorded", "RecordingReader", "RecordingWriter", "recording_to"]
