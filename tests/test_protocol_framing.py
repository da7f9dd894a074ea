"""COBS, CRC-32 framing and the streaming FrameDecoder of the spmdaq wire protocol."""

import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spmdaq.protocol import (
    MAX_CONTENT,
    MAX_ENCODED,
    MAX_PAYLOAD,
    BadCobsError,
    BadCrcError,
    BadLengthError,
    BadMagicError,
    EmptyFrameError,
    ErrorCode,
    Frame,
    FrameDecoder,
    OversizedFrameError,
    ProtocolError,
    TruncatedFrameError,
    VersionMismatchError,
    cobs_decode,
    cobs_encode,
    decode_frame,
    encode_frame,
    frame_content,
)

# Reference vectors from the COBS paper / Wikipedia article (without the 0x00 delimiter).
COBS_VECTORS = [
    (b"", b"\x01"),
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
    (bytes(range(2, 256)) + b"\x00", b"\xff" + bytes(range(2, 256)) + b"\x01\x01"),
    (bytes(range(3, 256)) + b"\x00\x01", b"\xfe" + bytes(range(3, 256)) + b"\x02\x01"),
]


@pytest.mark.parametrize(("raw", "encoded"), COBS_VECTORS)
def test_cobs_reference_vectors(raw: bytes, encoded: bytes) -> None:
    assert cobs_encode(raw) == encoded
    assert cobs_decode(encoded) == raw


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=1200) | st.lists(st.sampled_from([0, 1, 255]), max_size=800).map(bytes))
def test_cobs_round_trip_property(raw: bytes) -> None:
    enc = cobs_encode(raw)
    assert 0 not in enc
    assert len(raw) + 1 <= len(enc) <= len(raw) + len(raw) // 254 + 1
    assert cobs_decode(enc) == raw


def test_cobs_decoder_accepts_noncanonical_trailing_block() -> None:
    assert cobs_decode(b"\xff" + bytes(range(1, 255)) + b"\x01") == bytes(range(1, 255))


@pytest.mark.parametrize("bad", [b"\x05\x11\x22", b"\x02\x11\x00", b"\x00", b"\x03\x11"])
def test_cobs_decode_rejects_malformed(bad: bytes) -> None:
    with pytest.raises(BadCobsError) as info:
        cobs_decode(bad)
    assert info.value.code is ErrorCode.BAD_COBS


def test_frame_content_layout() -> None:
    content = frame_content(0x0B, 0x1234, b"\x01\x02\x03", flags=0x01)
    assert content[:7] == bytes([0xA1, 0x0B, 0x01, 0x34, 0x12, 0x03, 0x00])
    assert content[7:10] == b"\x01\x02\x03"
    assert content[10:] == struct.pack("<I", zlib.crc32(content[:10]))
    wire = encode_frame(0x0B, 0x1234, b"\x01\x02\x03", flags=0x01)
    assert wire[-1] == 0 and 0 not in wire[:-1]
    assert cobs_decode(wire[:-1]) == content


frame_args = st.tuples(
    st.integers(0, 255),
    st.integers(0, 0xFFFF),
    st.integers(0, 255),
    st.binary(max_size=600),
)


@settings(max_examples=150, deadline=None)
@given(st.lists(frame_args, min_size=1, max_size=6), st.data())
def test_decoder_round_trip_with_arbitrary_chunking(frames: list, data: st.DataObject) -> None:
    wire = b"".join(encode_frame(t, s, p, f) for t, s, f, p in frames)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=8)))
    dec = FrameDecoder()
    out = []
    for a, b in zip([0, *cuts], [*cuts, len(wire)], strict=True):
        out += dec.feed(wire[a:b])
    assert out == [Frame(t, s, f, p) for t, s, f, p in frames]
    assert dec.buffered == 0


def test_max_payload_frame_fits_and_larger_is_refused() -> None:
    payload = bytes(range(1, 256)) * (MAX_PAYLOAD // 255) + b"\x01" * (MAX_PAYLOAD % 255)
    wire = encode_frame(0xC0, 7, payload)
    assert len(wire) - 1 <= MAX_ENCODED
    assert decode_frame(wire[:-1]).payload == payload
    with pytest.raises(ValueError):
        encode_frame(0xC0, 7, payload + b"\x01")
    with pytest.raises(ValueError):
        encode_frame(0xC0, 0x10000, b"")


def _flip(data: bytes, bit: int) -> bytes:
    out = bytearray(data)
    out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


def test_crc_detects_every_single_bit_flip_of_the_content() -> None:
    content = frame_content(0x06, 3, bytes(range(0, 200, 3)))
    valid = encode_frame(0x0B, 4, b"")
    dec = FrameDecoder()
    for bit in range(len(content) * 8):
        out = dec.feed(cobs_encode(_flip(content, bit)) + b"\x00" + valid)
        assert len(out) == 2
        assert isinstance(out[0], BadCrcError) and out[0].code is ErrorCode.BAD_CRC
        assert out[1] == Frame(0x0B, 4, 0, b"")


def test_single_bit_flips_on_the_wire_never_yield_a_wrong_frame() -> None:
    good = Frame(0x06, 3, 0, bytes(range(0, 200, 3)))
    wire = encode_frame(good.msg_type, good.seq, good.payload)
    valid = encode_frame(0x0B, 4, b"")
    for bit in range((len(wire) - 1) * 8):
        dec = FrameDecoder()
        out = dec.feed(_flip(wire, bit) + valid)
        assert out[-1] == Frame(0x0B, 4, 0, b""), "decoder must resynchronise"
        assert all(isinstance(x, ProtocolError) for x in out[:-1])
        assert len(out) >= 2


def test_zero_length_frames_are_reported_and_skipped() -> None:
    valid = encode_frame(0x02, 9, b"")
    out = FrameDecoder().feed(b"\x00\x00" + valid + b"\x00")
    assert [type(x) for x in out] == [EmptyFrameError, EmptyFrameError, Frame, EmptyFrameError]
    assert out[0].code is ErrorCode.TRUNCATED
    assert isinstance(out[0], TruncatedFrameError)


def test_truncated_frame_then_next_frame_decodes() -> None:
    short = cobs_encode(frame_content(0x02, 9, b"")[:10]) + b"\x00"
    cut = encode_frame(0x06, 1, b"\x01" * 40)[:25] + b"\x00"  # cut mid-frame by line noise
    valid = encode_frame(0x02, 10, b"")
    out = FrameDecoder().feed(short + cut + valid)
    assert isinstance(out[0], TruncatedFrameError) and not isinstance(out[0], EmptyFrameError)
    assert isinstance(out[1], BadCobsError)  # the cut lands inside a COBS block
    assert out[2] == Frame(0x02, 10, 0, b"")


def test_length_field_mismatch_is_truncated_or_bad_length() -> None:
    def with_length(length: int, payload: bytes) -> bytes:
        body = bytes([0xA1, 0x0C, 0]) + struct.pack("<HH", 77, length) + payload
        return cobs_encode(body + struct.pack("<I", zlib.crc32(body))) + b"\x00"

    out = FrameDecoder().feed(with_length(9, b"\x00" * 8) + with_length(7, b"\x00" * 8))
    assert isinstance(out[0], TruncatedFrameError) and (out[0].msg_type, out[0].seq) == (0x0C, 77)
    assert isinstance(out[1], BadLengthError) and out[1].code is ErrorCode.BAD_LENGTH


@pytest.mark.parametrize(
    ("first_byte", "error"), [(0x51, BadMagicError), (0xA2, VersionMismatchError)]
)
def test_bad_magic_and_header_version(first_byte: int, error: type) -> None:
    body = bytes([first_byte, 0x02, 0, 1, 0, 0, 0])
    wire = cobs_encode(body + struct.pack("<I", zlib.crc32(body))) + b"\x00"
    out = FrameDecoder().feed(wire + encode_frame(0x02, 2, b""))
    assert isinstance(out[0], error)
    assert out[1] == Frame(0x02, 2, 0, b"")


def test_garbage_without_delimiter_is_bounded_and_reported_once() -> None:
    dec = FrameDecoder()
    errors = []
    for _ in range(30):
        errors += dec.feed(b"\x55" * 1000)
        assert dec.buffered <= MAX_ENCODED
    assert len(errors) == 1 and isinstance(errors[0], OversizedFrameError)
    assert errors[0].code is ErrorCode.OVERSIZED
    out = dec.feed(b"\x55\x00" + encode_frame(0x0B, 5, b"ok"))
    assert out == [Frame(0x0B, 5, 0, b"ok")]


def test_oversized_complete_frame() -> None:
    content = b"\xa1" * (MAX_CONTENT + 1)
    out = FrameDecoder().feed(cobs_encode(content) + b"\x00" + encode_frame(1, 1, b""))
    assert isinstance(out[0], OversizedFrameError)
    assert out[1] == Frame(1, 1, 0, b"")


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=3000), frame_args)
def test_decoder_resynchronises_after_random_garbage(garbage: bytes, args: tuple) -> None:
    t, s, f, p = args
    out = FrameDecoder().feed(garbage + b"\x00" + encode_frame(t, s, p, f))
    assert out[-1] == Frame(t, s, f, p)
    assert all(isinstance(x, Frame | ProtocolError) for x in out)
