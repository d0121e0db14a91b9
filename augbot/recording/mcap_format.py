"""MCAP's constants, shared by augbot's writer and reader: the magic and the record opcodes.

Format: https://mcap.dev/spec (records are ``opcode u8, length u64, body``, little-endian).
"""

from __future__ import annotations

from typing import Final

MAGIC: Final = b"\x89MCAP0\r\n"

OP_HEADER: Final = 0x01
OP_FOOTER: Final = 0x02
OP_SCHEMA: Final = 0x03
OP_CHANNEL: Final = 0x04
OP_MESSAGE: Final = 0x05
OP_CHUNK: Final = 0x06
OP_MESSAGE_INDEX: Final = 0x07
OP_CHUNK_INDEX: Final = 0x08
OP_STATISTICS: Final = 0x0B
OP_METADATA: Final = 0x0C
OP_METADATA_INDEX: Final = 0x0D
OP_SUMMARY_OFFSET: Final = 0x0E
OP_DATA_END: Final = 0x0F
