"""The panel line protocol: round trips, every reject reason, and fuzzing of the reader."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from station.hardware.panel_protocol import (
    KEYS, LED_STATES, MAX_FRAME, MAX_TEXT, REJECT_REASONS, Ack, Beep, Clear, FrameReader,
    Heartbeat, Hello, Key, LcdLine, Led, PanelFrameError, Query, checksum, encode,
    parse_frame, sanitize_text,
)


def wire(body: str, cs: int | None = None) -> bytes:
    """A frame with a correct (or the given) checksum."""
    raw = body.encode("latin-1")
    return b"$" + raw + b"*%02X\n" % (checksum(raw) if cs is None else cs)


ALL_FRAMES = [
    Key(0, "start"), Key(255, "estop"), Key(17, "7"), Heartbeat(0), Heartbeat(2**32 - 1),
    Hello(1, "fw-2.3.1+rc_1", 20, 4), Hello(99, "x", 40, 2), Query(),
    LcdLine(0, ""), LcdLine(3, "Scan 12/72, 5 deg  "), LcdLine(1, "~" * MAX_TEXT),
    Clear(), *[Led(s) for s in LED_STATES], Beep(1), Beep(5000), Ack(0), Ack(255),
]


@pytest.mark.parametrize("frame", ALL_FRAMES, ids=repr)
def test_every_frame_type_round_trips(frame):
    data = encode(frame)
    assert data.startswith(b"$") and data.endswith(b"\n") and len(data) <= MAX_FRAME
    assert parse_frame(data[1:-1]) == frame
    reader = FrameReader()
    assert reader.feed(data) == [frame] and reader.stats["ok"] == 1 and reader.rejected == 0


def test_checksum_is_the_nmea_xor():
    assert encode(Key(3, "start")) == b"$KEY,3,start*04\n"
    assert checksum(b"KEY,3,start") == 0x04
    assert parse_frame(b"KEY,3,start*04\r") == Key(3, "start")  # CRLF line ends are fine
    assert parse_frame(b"HB,1234*22") == parse_frame(b"HB,1234*22") == Heartbeat(1234)
    body = b"LED,red"
    assert parse_frame(body + b"*%02x" % checksum(body)) == Led("red")  # lower-case hex


@pytest.mark.parametrize("data, reason, words", [
    (wire("KEY,1,start", cs=0), "bad_checksum", "checksum 00"),
    (wire("FOO,1"), "unknown_type", "'FOO'"),
    (wire("KEY,1,jump"), "bad_fields", "key 'jump'"),
    (wire("KEY,256,ok"), "bad_fields", "seq=256"),
    (wire("KEY,-1,ok"), "bad_fields", "decimal"),
    (wire("KEY,1"), "bad_fields", "2 field"),
    (wire("KEY,1,ok,extra"), "bad_fields", "2 field"),
    (wire("CLR,now"), "bad_fields", "no fields"),
    (wire("LCD,4,hi"), "bad_fields", "line=4"),
    (wire("LCD,0," + "x" * (MAX_TEXT + 1)), "bad_fields", "at most 40"),
    (wire("LED,blue"), "bad_fields", "'blue'"),
    (wire("BEEP,0"), "bad_fields", "ms=0"),
    (wire("HELLO,1,bad fw!,20,4"), "bad_fields", "firmware"),
    (wire("HELLO,1,fw,20,9"), "bad_fields", "rows=9"),
    (b"$KEY,1,ok\n", "malformed", "checksum at the end"),
    (b"$KEY,1,ok*G1\n", "malformed", "hex"),
    (b"$KEY,1,ok*041\n", "malformed", "checksum at the end"),
    (wire("KEY,1,\x01ok"), "malformed", "0x01"),
    (b"$KEY,1,o\xffk*00\n", "malformed", "0xFF"),
])
def test_bad_frames_are_counted_under_their_reason(data, reason, words):
    reader = FrameReader()
    assert reader.feed(data + encode(Ack(9))) == [Ack(9)]  # the next frame still parses
    assert reader.stats[reason] == 1 and reader.rejected == 1, reader.stats
    assert words in reader.last_error
    with pytest.raises(PanelFrameError) as info:
        parse_frame(data[1:-1])
    assert info.value.reason == reason


def test_truncated_by_next_start_and_by_silence():
    reader = FrameReader(timeout_s=0.5)
    assert reader.feed(b"$KEY,1,st" + encode(Key(2, "ok"))) == [Key(2, "ok")]
    assert reader.stats["truncated"] == 1
    three, four = encode(Key(3, "start")), encode(Key(4, "start"))
    assert reader.feed(three[:9], now=10.0) == []
    assert reader.feed(three[9:], now=10.4) == [Key(3, "start")]  # slow but in time
    reader.feed(four[:9], now=20.0)
    reader.expire(20.6)  # silence: dropped even with no new byte
    assert reader.stats["truncated"] == 2
    assert reader.feed(four[9:], now=20.7) == []  # the tail alone is noise
    assert reader.stats["noise_bytes"] == len(four) - 9
    reader.feed(four[:9], now=30.0)
    assert reader.feed(four[9:], now=30.6) == []  # the gap is noticed on the next byte
    assert reader.stats["truncated"] == 3


def test_overlong_lines_are_skipped_to_the_newline():
    reader = FrameReader()
    junk = b"$LCD,0," + b"x" * 200 + b"\n"
    assert reader.feed(junk + encode(Clear())) == [Clear()]
    assert reader.stats["overlong"] == 1 and reader.stats["noise_bytes"] == 0
    # a MAX_FRAME-byte line reaches the parser (whose field limits reject it here);
    # one byte more is cut off as overlong before parsing
    at_limit = wire("LCD,0," + "y" * (MAX_FRAME - len(wire("LCD,0,"))))
    assert len(at_limit) == MAX_FRAME
    limit = FrameReader()
    assert limit.feed(at_limit) == [] and limit.stats["bad_fields"] == 1
    longer = FrameReader()
    assert longer.feed(at_limit[:-2] + b"yy\n") == [] and longer.stats["overlong"] == 1
    small = FrameReader(max_frame=20)
    assert small.feed(encode(LcdLine(0, "x" * 12)) + encode(Beep(5))) == [Beep(5)]
    assert small.stats["overlong"] == 1


def test_encoder_refuses_what_it_cannot_send():
    for frame, reason in [(LcdLine(0, "cost $5"), "bad_fields"), (LcdLine(0, "a*b"), "bad_fields"),
                          (LcdLine(0, "x" * 41), "bad_fields"), (LcdLine(0, "tab\t"), "bad_fields"),
                          (Key(1, "ok,x"), "bad_fields"), (Beep(0), "bad_fields"),
                          (Led("purple"), "bad_fields"), (Key(300, "ok"), "bad_fields")]:
        with pytest.raises(PanelFrameError) as info:
            encode(frame)
        assert info.value.reason == reason
    assert sanitize_text("a$b*c\té", 6) == "a?b?c?"


def test_bytes_split_anywhere_give_the_same_frames():
    stream = b"".join(encode(f) for f in ALL_FRAMES)
    reader = FrameReader()
    out = []
    for i in range(len(stream)):
        out += reader.feed(stream[i:i + 1])
    assert out == ALL_FRAMES


# --- fuzzing --------------------------------------------------------------------------

_text = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E,
                              blacklist_characters="$*"), max_size=MAX_TEXT)
frames = st.one_of(
    st.builds(Key, st.integers(0, 255), st.sampled_from(KEYS)),
    st.builds(Heartbeat, st.integers(0, 2**32 - 1)),
    st.builds(Hello, st.integers(1, 99), st.from_regex(r"[A-Za-z0-9._+-]{1,16}", fullmatch=True),
              st.integers(1, 40), st.integers(1, 4)),
    st.just(Query()), st.just(Clear()),
    st.builds(LcdLine, st.integers(0, 3), _text),
    st.builds(Led, st.sampled_from(LED_STATES)),
    st.builds(Beep, st.integers(1, 5000)),
    st.builds(Ack, st.integers(0, 255)),
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400), st.integers(1, 50))
def test_random_bytes_never_crash_the_reader(data, chunk):
    reader = FrameReader()
    out = []
    for i in range(0, len(data), chunk):
        out += reader.feed(data[i:i + chunk], now=float(i))
    assert reader.stats["ok"] == len(out)
    assert set(reader.stats) >= set(REJECT_REASONS)
    for frame in out:  # anything accepted is a well-formed frame
        assert parse_frame(encode(frame)[1:-1]) == frame


def _is_subsequence(needles, haystack):
    it = iter(haystack)
    return all(any(n == h for h in it) for n in needles)


# line noise, and the nastier kind: a '$' followed by a long run without a newline
garbage = st.one_of(st.binary(max_size=80),
                    st.binary(min_size=60, max_size=150).map(
                        lambda b: b"$" + b.replace(b"\n", b"")))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(garbage, frames, st.booleans(), st.integers(0, 63),
                          st.integers(1, 255)), max_size=12),
       st.binary(max_size=40), st.integers(1, 17))
def test_valid_frames_survive_interleaved_garbage(items, tail, chunk):
    stream, expected = b"", []
    for garbage, frame, corrupt, pos, flip in items:
        data = bytearray(encode(frame))
        if corrupt:
            data[pos % len(data)] ^= flip
        else:
            expected.append(frame)
        stream += garbage + bytes(data)
    stream += tail
    reader = FrameReader(timeout_s=None)
    out = []
    for i in range(0, len(stream), chunk):
        out += reader.feed(stream[i:i + chunk])
    assert _is_subsequence(expected, out), (expected, out)
