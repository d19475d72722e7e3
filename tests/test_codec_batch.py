"""decode_frames: many frames at once, each exactly what decode_frame gives (the Frame, or the
ProtocolError and its reason), whatever the layout, the ranges or the damage."""

import msgpack
import numpy as np
import pytest

from protocol.codec import decode_frame, decode_frames, encode_frame
from protocol.limits import ProtocolError
from protocol.messages import WIRE_MODES, Frame
from protocol.quantize import QuantRange, Ranges

POSE_LO = np.array([-0.8, -0.8, -0.8, -200.0, -200.0, 0.5])
POSE_HI = np.array([0.8, 0.8, 0.8, 200.0, 200.0, 2.0])


def ranges_of(rng, m):
    """Ranges with a random mix of 8- and 16-bit parameters and random bounds."""
    lo = rng.uniform(-5, -1, m)
    return Ranges(QuantRange.build(POSE_LO, POSE_HI, rng.choice([8, 16], 6)),
                  QuantRange.build(lo, lo + rng.uniform(0.5, 8, m), rng.choice([8, 16], m)))


def frame_of(rng, m, seq):
    return Frame(seq=seq, capture_time=float(rng.uniform(0, 2e9)), pose=rng.uniform(POSE_LO, POSE_HI),
                 appearance=rng.uniform(-6, 6, m), fit_error=float(rng.uniform(0, 5)),
                 mode=WIRE_MODES[int(rng.integers(len(WIRE_MODES)))])


def outcome(decode):
    try:
        return decode()
    except ProtocolError as exc:
        return exc


def same(a, b):
    if isinstance(a, ProtocolError) or isinstance(b, ProtocolError):
        return type(a) is type(b) and a.reason == b.reason
    return (a == b and a.mode == b.mode and a.fit_error == b.fit_error
            and a.pose.dtype == b.pose.dtype == np.float64 and a.appearance.shape == b.appearance.shape
            and not b.pose.flags.writeable and not b.appearance.flags.writeable)


def test_a_batch_decodes_as_frame_by_frame_across_ranges_sizes_and_number_widths():
    rng = np.random.default_rng(0)
    payloads, ranges = [], []
    # seq in every msgpack width (fixint, uint8, uint16, uint32), several C_G lengths
    for seq in [0, 5, 127, 128, 255, 256, 65535, 65536, 2**32 - 1] * 3:
        r = ranges_of(rng, int(rng.integers(1, 40)))
        payloads.append(encode_frame(frame_of(rng, r.n_appearance, seq), r))
        ranges.append(r)
    got = decode_frames(payloads, ranges)
    assert len(got) == len(payloads)
    for payload, r, g in zip(payloads, ranges, got, strict=True):
        assert isinstance(g, Frame)
        assert same(decode_frame(payload, r), g)


def test_damaged_and_unusual_payloads_get_decode_frames_own_answer():
    rng = np.random.default_rng(1)
    r = ranges_of(rng, 24)
    good = encode_frame(frame_of(rng, 24, 1000), r)
    other = ranges_of(rng, 24)
    fields = msgpack.unpackb(good)
    unusual = [
        msgpack.packb([*fields, "from a newer sender"], use_bin_type=True),   # extra field
        msgpack.packb([fields[0], fields[1], float(fields[2]), fields[3], float(fields[4]),
                       fields[5], fields[6]], use_bin_type=True),            # fit_error as float64
        msgpack.packb([*fields[:2], 17, *fields[3:]], use_bin_type=True),    # an integer time
        msgpack.packb([*fields[:4], -1.0, *fields[5:]], use_bin_type=True),  # negative fit error
        msgpack.packb([*fields[:2], float("nan"), *fields[3:]], use_bin_type=True),
        msgpack.packb([2, *fields[1:]], use_bin_type=True),                   # other version
        msgpack.packb([*fields[:3], 99, *fields[4:]], use_bin_type=True),     # unknown mode
        good + b"\x00", good[:-1], b"", bytearray(good), memoryview(good), "text",
    ]
    damaged = []
    for _ in range(300):
        b = bytearray(good)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(len(b)))] = int(rng.integers(256))
        damaged.append(bytes(b))
    payloads = unusual + damaged + [good, good]
    ranges = [r] * (len(payloads) - 1) + [other]   # the last one with another player's ranges
    got = decode_frames(payloads, ranges)
    for payload, rr, g in zip(payloads, ranges, got, strict=True):
        assert same(outcome(lambda p=payload, q=rr: decode_frame(p, q)), g), payload
    assert isinstance(got[-2], Frame) and isinstance(got[-1], ProtocolError)
    assert got[-1].reason == "ranges"
    assert isinstance(got[0], Frame) and got[0] == got[-2]


def test_decode_frames_needs_one_ranges_per_payload():
    assert decode_frames([], []) == []
    with pytest.raises(ValueError):
        decode_frames([b"x"], [])


def test_the_errors_of_a_batch_keep_nothing_of_the_decoder_alive():
    """A step of a few thousand rejected frames must not hold each decoder's buffers until it ends:
    the errors come back without a traceback or the exception they were raised from."""
    import tracemalloc

    rng = np.random.default_rng(5)
    r = ranges_of(rng, 12)
    good = encode_frame(frame_of(rng, 12, 1), r)
    bad = [good[:-3], b"\xc1" + good[1:], good + b"\x00"]  # truncated, not msgpack, trailing bytes
    payloads = [bad[i % 3] for i in range(3000)]
    tracemalloc.start()
    try:
        out = decode_frames(payloads, [r] * len(payloads))
        kept, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert all(isinstance(e, ProtocolError) for e in out)
    assert {e.reason for e in out} >= {"truncated", "trailing"}
    assert all(e.__traceback__ is None and e.__context__ is None for e in out)
    assert kept < 4 * 2**20, kept  # with the decoders' frames kept: ~20 KB each, 60 MB
