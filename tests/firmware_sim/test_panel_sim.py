"""SimulatedPanel spoken to in raw frames through pyserial, as docs/front-panel.md says."""

from __future__ import annotations

import time

import pytest
import serial

from firmware_sim.panel import SimulatedPanel
from station.clock import VirtualClock
from station.hardware.panel_protocol import (
    Ack, Beep, Clear, FrameReader, Heartbeat, Hello, Key, LcdLine, Led, Query, encode,
)


class Station:
    """A bare client: raw pyserial plus the shared reader."""

    def __init__(self, url: str) -> None:
        self.port = serial.serial_for_url(url, timeout=0)
        self.reader = FrameReader(timeout_s=None)
        self.frames: list = []

    def send(self, *frames) -> None:
        self.port.write(b"".join(encode(f) for f in frames))

    def wait_for(self, kind, n=1, timeout=3.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.frames += self.reader.feed(self.port.read(4096))
            got = [f for f in self.frames if isinstance(f, kind)]
            if len(got) >= n:
                return got
            time.sleep(0.005)
        raise AssertionError(f"fewer than {n} {kind.__name__} frames; got {self.frames}")

    def settle(self, s=0.05):
        time.sleep(s)
        self.frames += self.reader.feed(self.port.read(4096))


@pytest.fixture
def rig():
    clock = VirtualClock()
    sim = SimulatedPanel(clock, cols=16, rows=2, firmware="fw-9", retransmit_s=0.2,
                         max_retransmits=2).start()
    station = Station(sim.url)
    yield clock, sim, station
    station.port.close()
    sim.close()


def until(cond, timeout=3.0):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "condition not met"
        time.sleep(0.005)


def test_query_is_answered_with_hello_and_heartbeats_follow_the_clock(rig):
    clock, sim, st = rig
    st.send(Query())
    assert st.wait_for(Hello)[0] == Hello(1, "fw-9", 16, 2)
    clock.advance(1.0)
    st.wait_for(Heartbeat)
    st.settle()
    before = len([f for f in st.frames if isinstance(f, Heartbeat)])
    clock.advance(0.5)
    st.settle()
    assert len([f for f in st.frames if isinstance(f, Heartbeat)]) == before  # not yet
    clock.advance(0.5)
    assert len(st.wait_for(Heartbeat, before + 1)) == before + 1
    st.settle()
    assert len([f for f in st.frames if isinstance(f, Heartbeat)]) == before + 1  # not more


def test_key_frames_repeat_until_acked_then_give_up(rig):
    clock, sim, st = rig
    seq = sim.press("start")
    assert st.wait_for(Key)[0] == Key(seq, "start")
    for n in (2, 3):  # repeats after retransmit_s, twice (max_retransmits=2)
        clock.advance(0.25)
        assert st.wait_for(Key, n)[-1] == Key(seq, "start")
    clock.advance(0.25)
    st.settle()
    until(lambda: sim.pending == [])  # gave up
    assert len([f for f in st.frames if isinstance(f, Key)]) == 3
    seq2 = sim.press("9")
    assert seq2 == (seq + 1) % 256
    st.send(Ack(seq2))
    until(lambda: sim.acked == [seq2] and sim.pending == [])
    clock.advance(1.0)
    st.settle()
    assert len([f for f in st.frames if isinstance(f, Key)]) == 4  # acked: no repeat


def test_display_led_and_buzzer(rig):
    clock, sim, st = rig
    st.send(LcdLine(0, "a line longer than sixteen"), LcdLine(1, "two"),
            LcdLine(3, "no such row"), Led("amber"), Beep(40))
    until(lambda: sim.beeps == [40])
    assert sim.lcd_lines() == ["a line longer th", "two".ljust(16)]
    assert sim.led == "amber"
    st.send(Clear())
    until(lambda: sim.lcd_lines() == [" " * 16] * 2)


def test_bad_frames_from_the_station_are_counted(rig):
    clock, sim, st = rig
    st.port.write(b"$LED,red*00\n$LED,green\n~~~$LCD," + b"z" * 90 + b"\n")
    st.send(Led("red"))
    until(lambda: sim.led == "red")
    assert sim.stats["bad_checksum"] == 1 and sim.stats["malformed"] == 1
    assert sim.stats["overlong"] == 1 and sim.stats["noise_bytes"] == 3


def test_operator_hooks_and_faults(rig):
    clock, sim, st = rig
    with pytest.raises(ValueError, match="no key 'enter'"):
        sim.press("enter")
    assert sim.type_digits("P0042") == [0, 1, 2, 3]
    keys = st.wait_for(Key, 4)
    assert [k.key for k in keys] == ["0", "0", "4", "2"]
    sim.sim_mute = True
    sim.press("ok")
    clock.advance(2.0)
    st.settle()
    assert len([f for f in st.frames if isinstance(f, Key)]) == 4
    sim.sim_mute = False
    sim.inject(b"\x00garbage")
    sim.reboot()
    assert st.wait_for(Hello)[-1].firmware == "fw-9"
    assert st.reader.stats["noise_bytes"] == len(b"\x00garbage")
    assert sim.press("up") == 0  # sequence numbers restart at boot
