"""device.protocol and device.spots: frames, every cause of a dropped line, a fuzz test against an independent
checker."""

import functools
import math
import operator
import re

import numpy as np
import pytest
from oracles import framed

from dual_psd_calib.core.sensors import QuadrantPSD
from dual_psd_calib.device.fake import corrupt, sample_line
from dual_psd_calib.device.protocol import (
    CAUSES,
    FrameError,
    LineSplitter,
    PositionFrame,
    QuadrantFrame,
    SequenceTracker,
    checksum,
    format_psd2,
    format_psq,
    parse_line,
)
from dual_psd_calib.device.spots import DeviceConfig, frame_spots


def test_checksum_is_the_xor_of_the_body(rng):
    for n in list(range(0, 70)) + [255]:
        body = rng.bytes(n)
        assert checksum(body) == functools.reduce(operator.xor, body, 0)


def test_position_frame_in_metres():
    f = parse_line(b"$PSD2,17,12.5,-3.25,880.5,0.001,-0.000001,0*" + b"%02X" % checksum(
        b"PSD2,17,12.5,-3.25,880.5,0.001,-0.000001,0") + b"\r\n")
    assert f == PositionFrame(17, 12.5e-6, -3.25e-6, 880.5, 0.001e-6, -0.000001e-6, 0.0)
    # \n alone, lower-case hex, no line ending at all
    body = b"PSD2,0,1,2,3,4,5,6"
    hh = "%02x" % checksum(body)
    assert parse_line(framed(body, hh)[:-2] + b"\n").seq == 0
    assert parse_line(framed(body)[:-2]).x2_m == pytest.approx(4e-6, abs=0)


def test_round_trip_to_1e_9_m(rng):
    for _ in range(200):
        s1, s2 = rng.uniform(-5e-3, 5e-3, 2), rng.uniform(-5e-3, 5e-3, 2)
        seq = int(rng.integers(0, 65536))
        f = parse_line(format_psd2(seq, *s1, 10.0, *s2, 20.0))
        assert f.seq == seq and abs(f.x1_m - s1[0]) < 1e-9 and abs(f.y2_m - s2[1]) < 1e-9


def test_quadrant_frame_through_the_quadrant_model(rng):
    q1 = QuadrantPSD(spot_radius_m=1.2e-3, gap_m=20e-6, gains=(1.0, 1.05, 0.97, 1.02))
    q2 = QuadrantPSD(spot_radius_m=0.8e-3)
    cfg = DeviceConfig(frame_format="quadrant", min_intensity=5.0, quadrant1=q1, quadrant2=q2)
    for _ in range(50):
        s1, s2 = rng.uniform(-4e-4, 4e-4, 2), rng.uniform(-3e-4, 3e-4, 2)
        line = sample_line("quadrant", 3, s1, s2, intensity=1000.0, quadrant1=q1, quadrant2=q2)
        f = parse_line(line)
        assert isinstance(f, QuadrantFrame)
        got1, got2 = frame_spots(f, cfg)
        assert np.allclose(got1, s1, atol=1e-9, rtol=0) and np.allclose(got2, s2, atol=1e-9, rtol=0)
    # Too little light: NaN, not a position.
    dim = parse_line(sample_line("quadrant", 4, (1e-4, 0), (1e-4, 0), intensity=4.0, quadrant1=q1, quadrant2=q2))
    assert all(math.isnan(v) for s in frame_spots(dim, cfg) for v in s)


def test_min_intensity_gives_nan_per_psd():
    cfg = DeviceConfig(min_intensity=50.0)
    s1, s2 = frame_spots(parse_line(format_psd2(1, 1e-6, 2e-6, 49.9, 3e-6, 4e-6, 50.0)), cfg)
    assert math.isnan(s1[0]) and math.isnan(s1[1]) and s2 == pytest.approx((3e-6, 4e-6), abs=1e-15)
    with pytest.raises(FrameError) as e:
        frame_spots(parse_line(format_psq(1, (1, 1, 1, 1), (1, 1, 1, 1))), cfg)
    assert e.value.cause == "wrong_format"


GOOD = b"PSD2,5,1.0,2.0,3.0,4.0,5.0,6.0"


@pytest.mark.parametrize("line, cause", [
    (framed(GOOD) [:-2] + b"0" * 300 + b"\r\n", "too_long"),
    (b"$PSD2,5,1.0,\x00,3.0*00\r\n", "binary"),
    (b"$PSD2,5,1.0,\xc3\xa9,3.0*00\r\n", "binary"),
    (framed(GOOD)[1:], "no_start"),
    (b"$" + GOOD + b"\r\n", "no_checksum"),
    (b"$" + GOOD + b"*G1\r\n", "no_checksum"),
    (framed(GOOD, "00"), "bad_checksum"),
    (framed(b"GPGGA,1,2"), "unknown_type"),
    (framed(b"PSD2,5,1.0,2.0,3.0,4.0,5.0"), "field_count"),
    (framed(b"PSQ,5,1,2,3,4,5,6,7,8,9"), "field_count"),
    (framed(b"PSD2,5,1.0,abc,3.0,4.0,5.0,6.0"), "not_numeric"),
    (framed(b"PSD2,5,1.0, 2.0,3.0,4.0,5.0,6.0"), "not_numeric"),
    (framed(b"PSD2,5,1_0,2.0,3.0,4.0,5.0,6.0"), "not_numeric"),
    (framed(b"PSD2,-5,1.0,2.0,3.0,4.0,5.0,6.0"), "not_numeric"),
    (framed(b"PSD2,65536,1.0,2.0,3.0,4.0,5.0,6.0"), "not_numeric"),
    (framed(b"PSD2,5,1.0,2.0,,4.0,5.0,6.0"), "not_numeric"),
    (framed(b"PSD2,5,nan,2.0,3.0,4.0,5.0,6.0"), "not_finite"),
    (framed(b"PSD2,5,1.0,2.0,3.0,-inf,5.0,6.0"), "not_finite"),
    (framed(b"PSD2,5,1e999,2.0,3.0,4.0,5.0,6.0"), "not_finite"),
    (framed(b"PSD2,5,1.0,2.0,-3.0,4.0,5.0,6.0"), "out_of_range"),
    (framed(b"PSQ,5,1,2,3,4,5,6,-7,8"), "out_of_range"),
])
def test_every_cause(line, cause):
    assert cause in CAUSES
    with pytest.raises(FrameError) as e:
        parse_line(line)
    assert e.value.cause == cause, e.value


def test_splitter_never_joins_two_lines():
    sp = LineSplitter()
    a, b = format_psd2(1, 0, 0, 1, 0, 0, 1), format_psd2(2, 0, 0, 1, 0, 0, 1)
    assert sp.feed(a[:10]) == [] and sp.feed(a[10:] + b[:5]) == [a]
    assert sp.feed(b[5:]) == [b]
    # An over-long line is dropped up to its newline; the next line is intact.
    assert sp.feed(b"$PSD2" + b"9" * 600) == [] and sp.feed(b"99\r\n" + a) == [a]
    assert sp.too_long == 1
    # After a reconnect the partial line is forgotten.
    sp.feed(a[:20])
    sp.reset()
    assert sp.feed(a[20:] + b) == [a[20:], b]         # the fragment is a line of its own (and will not parse)
    with pytest.raises(FrameError):
        parse_line(a[20:])


def test_sequence_gaps():
    t = SequenceTracker()
    for s in (65533, 65534, 65535, 0, 1, 4, 5, 9):
        t.update(s)
    assert (t.gaps, t.missing, t.restarts) == (2, 5, 0)
    t.update(2)                                          # backwards: a device restart, not a gap
    assert t.restarts == 1 and t.gaps == 2
    t.reset()
    assert t.update(100) == 0


# ------------------------------------------------------------------------ fuzz

_NUM = rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_ORACLE = {
    b"PSD2": re.compile(rb"PSD2,(\d{1,5})" + (rb"," + _NUM) * 6),
    b"PSQ": re.compile(rb"PSQ,(\d{1,5})" + (rb"," + _NUM) * 8),
}


def oracle(line: bytes):
    """An independent statement of the contract: the numbers of a valid line, or None."""
    if line.endswith(b"\r\n"):
        line = line[:-2]
    elif line.endswith(b"\n"):
        line = line[:-1]
    m = re.fullmatch(rb"\$([\x20-\x7e]*)\*([0-9A-Fa-f]{2})", line)
    if not m or len(line) > 256:
        return None
    body = m.group(1)
    x = 0
    for ch in body:
        x ^= ch
    if x != int(m.group(2), 16):
        return None
    kind = body.split(b",")[0]
    if kind not in _ORACLE or not _ORACLE[kind].fullmatch(body):
        return None
    fields = body.split(b",")
    if int(fields[1]) > 65535:
        return None
    values = [float(v) for v in fields[2:]]
    if not all(math.isfinite(v) for v in values):
        return None
    sums = [values[2], values[5]] if kind == b"PSD2" else values
    if min(sums) < 0:
        return None
    return int(fields[1]), values


def test_fuzz_parser_against_the_oracle():
    """100 000+ random and mutated lines: the parser never crashes and accepts exactly the valid ones."""
    rng = np.random.default_rng(20261212)
    cfg = DeviceConfig()
    q = QuadrantPSD()
    seeds = [format_psd2(int(rng.integers(0, 65536)), *rng.uniform(-5e-3, 5e-3, 2), rng.uniform(0, 1e3),
                         *rng.uniform(-5e-3, 5e-3, 2), rng.uniform(0, 1e3)) for _ in range(200)]
    seeds += [sample_line("quadrant", int(rng.integers(0, 65536)), rng.uniform(-5e-4, 5e-4, 2),
                          rng.uniform(-5e-4, 5e-4, 2), quadrant1=q, quadrant2=q) for _ in range(100)]
    alphabet = b"$*,.-+eE0123456789ABCDEFPSQDnaif \r\n\x00\xff"
    n = accepted = 0
    for i in range(110_000):
        kind = i % 5
        if kind == 4:                                     # a digit changed, checksum recomputed: still valid
            body = bytearray(seeds[int(rng.integers(0, len(seeds)))][1:-5])
            digits = [j for j, ch in enumerate(body) if 0x30 <= ch <= 0x39 and j > 5]
            body[digits[int(rng.integers(0, len(digits)))]] = 0x30 + int(rng.integers(0, 10))
            line = framed(bytes(body))
        elif kind == 0:                                     # a valid line, mutated 1-3 times
            line = seeds[int(rng.integers(0, len(seeds)))]
            for _ in range(int(rng.integers(1, 4))):
                line = corrupt(line, rng)
        elif kind == 1:                                   # random bytes
            line = rng.bytes(int(rng.integers(0, 300)))
        elif kind == 2:                                   # random protocol-ish characters
            picks = rng.integers(0, len(alphabet), int(rng.integers(0, 120)))
            line = bytes(alphabet[j] for j in picks)
        else:                                             # random fields, framed with a correct checksum
            vals = [rng.choice([b"1", b"-0.5", b"1e3", b"nan", b"", b"x", b"7" * 12, b"-1", b".5", b"5."])
                    for _ in range(int(rng.integers(6, 11)))]
            line = framed(rng.choice([b"PSD2", b"PSQ", b"PSD"]) + b"," + str(int(rng.integers(0, 70000))).encode()
                          + b"," + b",".join(vals))
        n += 1
        expected = oracle(line)
        try:
            frame = parse_line(line)
        except FrameError as exc:
            assert expected is None, (line, exc)
            assert exc.cause in CAUSES
            continue
        assert expected is not None, line
        accepted += 1
        seq, values = expected
        assert frame.seq == seq
        if isinstance(frame, PositionFrame):
            assert frame.x1_m == values[0] / 1e6 and frame.sum2 == values[5]
            frame_spots(frame, cfg)
        else:
            assert frame.currents2[3] == values[7]
    assert n >= 100_000 and accepted > 20_000
