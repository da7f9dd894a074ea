"""COBS framing, frame header and CRC-32 of the spmdaq wire protocol (docs/protocol.md).

Wire frame = COBS(header | payload | crc32) followed by one 0x00 delimiter.
Header (7 bytes, little endian): magic/version u8 (0xA1), type u8, flags u8, seq u16, length u16.
crc32 = zlib.crc32(header | payload) as u32 little endian.

Pure functions, no I/O.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntFlag

from cobs import cobs as _cobs

from .errors import (
    BadCobsError,
    BadCrcError,
    BadLengthError,
    BadMagicError,
    EmptyFrameError,
    OversizedFrameError,
    ProtocolError,
    TruncatedFrameError,
    VersionMismatchError,
)

MAGIC = 0xA0  # high nibble of header byte 0
HEADER_VERSION = 1  # low nibble of header byte 0: header layout version (frozen)
MAGIC_VERSION = MAGIC | HEADER_VERSION

HEADER = struct.Struct("<BBBHH")
HEADER_SIZE = HEADER.size  # 7
CRC_SIZE = 4
MAX_PAYLOAD = 4096
MIN_CONTENT = HEADER_SIZE + CRC_SIZE  # 11
MAX_CONTENT = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE  # 4107
# COBS adds one code byte per started run of 254 bytes: bound on the encoded length
MAX_ENCODED = MAX_CONTENT + MAX_CONTENT // 254 + 1  # 4124, excluding the delimiter
DELIMITER = b"\x00"
SEQ_MODULUS = 1 << 16


class FrameFlags(IntFlag):
    """Header flags byte. Bits not listed are reserved: send 0, ignore on receipt."""

    NONE = 0x00
    ASYNC = 0x01  # pushed by the target, not a reply; seq is the async sequence counter


@dataclass(frozen=True)
class Frame:
    """One decoded frame. ``msg_type`` is a raw u8 (may be unknown to this codec)."""

    msg_type: int
    seq: int
    flags: int
    payload: bytes

    @property
    def is_async(self) -> bool:
        return bool(self.flags & FrameFlags.ASYNC)


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing (Cheshire & Baker); output contains no 0x00.

    Canonical form: a run of 254 non-zero bytes is closed by code 0xFF, and no trailing
    empty block is emitted when the data ends right after such a run. The `cobs` package's
    C implementation does the work (pure Python is ~1000x slower on zero-dense samples).
    """
    return _cobs.encode(bytes(data))


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode` (``data`` without the delimiter).

    Raises BadCobsError on a 0x00 byte or a block that runs past the end.
    """
    try:
        return _cobs.decode(bytes(data))
    except _cobs.DecodeError as exc:
        raise BadCobsError(f"COBS decoding failed: {exc}") from None


def frame_content(msg_type: int, seq: int, payload: bytes, flags: int = 0) -> bytes:
    """Header | payload | crc32, i.e. the frame before COBS encoding."""
    if not 0 <= msg_type <= 0xFF:
        raise ValueError(f"msg_type {msg_type} not a u8")
    if not 0 <= seq < SEQ_MODULUS:
        raise ValueError(f"seq {seq} not a u16")
    if not 0 <= flags <= 0xFF:
        raise ValueError(f"flags {flags} not a u8")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = HEADER.pack(MAGIC_VERSION, msg_type, flags, seq, len(payload)) + bytes(payload)
    return body + struct.pack("<I", zlib.crc32(body))


def encode_frame(msg_type: int, seq: int, payload: bytes, flags: int = 0) -> bytes:
    """Complete wire bytes of one frame: COBS(content) followed by the 0x00 delimiter."""
    return cobs_encode(frame_content(msg_type, seq, payload, flags)) + DELIMITER


def parse_frame_content(content: bytes) -> Frame:
    """Validate a COBS-decoded frame (header | payload | crc32) and return it.

    Checks, in this order: minimum size, maximum size, CRC, magic, header version,
    length field (longer than the bytes present: TRUNCATED; shorter: BAD_LENGTH).
    """
    if len(content) == 0:
        raise EmptyFrameError("zero-length frame")
    if len(content) < MIN_CONTENT:
        raise TruncatedFrameError(f"frame of {len(content)} bytes is shorter than {MIN_CONTENT}")
    if len(content) > MAX_CONTENT:
        raise OversizedFrameError(f"frame of {len(content)} bytes exceeds {MAX_CONTENT}")
    body, crc_bytes = content[:-CRC_SIZE], content[-CRC_SIZE:]
    (crc,) = struct.unpack("<I", crc_bytes)
    if zlib.crc32(body) != crc:
        raise BadCrcError(f"crc32 0x{zlib.crc32(body):08x} != 0x{crc:08x}")
    magic_version, msg_type, flags, seq, length = HEADER.unpack_from(body)
    if magic_version & 0xF0 != MAGIC:
        raise BadMagicError(f"header byte 0x{magic_version:02x}")
    if magic_version & 0x0F != HEADER_VERSION:
        raise VersionMismatchError(f"header version {magic_version & 0x0F}")
    payload = body[HEADER_SIZE:]
    if length > len(payload):
        raise TruncatedFrameError(
            f"length field {length} > {len(payload)} payload bytes", msg_type=msg_type, seq=seq
        )
    if length < len(payload):
        raise BadLengthError(
            f"length field {length} < {len(payload)} payload bytes", msg_type=msg_type, seq=seq
        )
    return Frame(msg_type, seq, flags, bytes(payload))


def decode_frame(encoded: bytes) -> Frame:
    """Decode one COBS-encoded frame given without its 0x00 delimiter."""
    if len(encoded) > MAX_ENCODED:
        raise OversizedFrameError(f"encoded frame of {len(encoded)} bytes exceeds {MAX_ENCODED}")
    return parse_frame_content(cobs_decode(encoded))


class FrameDecoder:
    """Streaming decoder: feed arbitrary byte chunks, get frames and errors in order.

    Each 0x00 ends a frame; a bad frame yields a ProtocolError object and decoding resumes
    with the byte after that delimiter. At most ``max_encoded`` bytes are buffered: a longer
    run without delimiter yields one OversizedFrameError and is discarded up to the next 0x00.
    """

    def __init__(self, max_encoded: int = MAX_ENCODED) -> None:
        self.max_encoded = max_encoded
        self._buf = bytearray()
        self._discarding = False

    @property
    def buffered(self) -> int:
        """Bytes held while waiting for a delimiter (never more than ``max_encoded``)."""
        return len(self._buf)

    def reset(self) -> None:
        self._buf.clear()
        self._discarding = False

    def feed(self, data: bytes) -> list[Frame | ProtocolError]:
        out: list[Frame | ProtocolError] = []
        pieces = bytes(data).split(DELIMITER)
        for i, piece in enumerate(pieces):
            last = i == len(pieces) - 1
            if not self._discarding:
                if len(self._buf) + len(piece) > self.max_encoded:
                    out.append(OversizedFrameError(f"no delimiter within {self.max_encoded} bytes"))
                    self._buf.clear()
                    self._discarding = True
                else:
                    self._buf += piece
            if last:
                break
            # a delimiter follows this piece: the frame is complete
            if self._discarding:
                self._discarding = False
            else:
                try:
                    out.append(parse_frame_content(cobs_decode(bytes(self._buf))))
                except ProtocolError as exc:
                    out.append(exc)
            self._buf.clear()
        return out
