"""SerialFrontPanel against SimulatedPanel over a real pseudo-terminal (pyserial, termios)."""

from __future__ import annotations

import time

import pytest

from firmware_sim.panel import SimulatedPanel
from station.clock import RealClock, VirtualClock
from station.hardware.panel import PanelLinkError, SerialFrontPanel
from station.hardware.panel_protocol import Led, checksum
from station.hardware.protocols import FrontPanel, KeyEvent


def wait_until(cond, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.005)
    raise AssertionError("condition not met within %.1f s" % timeout)


@pytest.fixture
def link():
    clock = RealClock()
    sim = SimulatedPanel(clock, cols=20, rows=4).start()
    panel = SerialFrontPanel(sim.url, clock, width=20, lines=4)
    panel.open()
    wait_until(lambda: panel.hello is not None)
    yield sim, panel
    panel.close()
    sim.close()


def collect_keys(panel, n, timeout=3.0):
    keys: list[KeyEvent] = []
    wait_until(lambda: keys.extend(panel.poll_keys()) or len(keys) >= n, timeout)
    return [k.key for k in keys]


def test_hello_and_protocol(link):
    sim, panel = link
    assert isinstance(panel, FrontPanel)
    assert (panel.hello.cols, panel.hello.rows, panel.hello.firmware) == (20, 4, "sim-1.0")
    assert panel.connected
    assert panel.poll_keys() == []  # nothing pressed, never blocks


def test_pressed_keys_arrive_in_order_and_are_acked(link):
    sim, panel = link
    sim.press("start")
    sim.type_digits("P00123")
    sim.press("estop")
    assert collect_keys(panel, 7) == ["start", "0", "0", "1", "2", "3", "estop"]
    wait_until(lambda: sim.pending == [])
    assert sorted(sim.acked) == list(range(7))
    assert panel.stats["keys"] == 7 and panel.stats["duplicate_keys"] == 0


def test_show_writes_the_lcd_cut_and_padded(link):
    sim, panel = link
    panel.show(["Ready", "Plant P00123, 72 views", "a$b\tc"])
    expect = ["Ready".ljust(20), "Plant P00123, 72 vie", "a?b?c".ljust(20), " " * 20]
    wait_until(lambda: sim.lcd_lines() == expect)
    sent = panel.stats["tx_frames"]
    panel.show(["Ready", "Plant P00123, 72 views", "a$b\tc"])  # unchanged: nothing sent
    panel.show(["Ready", "Scanning 1/72"])
    wait_until(lambda: sim.lcd_lines() == [expect[0], "Scanning 1/72".ljust(20)] + [" " * 20] * 2)
    assert panel.stats["tx_frames"] == sent + 2
    assert sim.stats["ok"] > 0 and sum(v for k, v in sim.stats.items() if k != "ok") == 0


def test_led_and_beep(link):
    sim, panel = link
    panel.set_led("blink-red")
    panel.beep(250)
    panel.beep(99999)  # clamped to the protocol's 5000 ms
    wait_until(lambda: sim.led == "blink-red" and sim.beeps == [250, 5000])
    with pytest.raises(ValueError, match="purple"):
        panel.set_led("purple")


def test_garbage_is_counted_and_later_frames_still_work(link):
    sim, panel = link
    sim.inject(b"\x00\xff\x13 line noise \r\n")
    sim.inject(b"$KEY,1,start*00\n")  # bad checksum
    sim.inject(b"$BOGUS*" + b"%02X" % 0 + b"\n")
    sim.inject(b"$KEY,4,st")  # cut short by the next frame
    sim.inject(b"$LCD," + b"x" * 100 + b"\n")  # overlong
    sim.press("ok")
    assert collect_keys(panel, 1) == ["ok"]
    stats = panel.stats
    assert stats["noise_bytes"] == len(b"\x00\xff\x13 line noise \r\n")
    assert stats["bad_checksum"] == 2 and stats["truncated"] == 1 and stats["overlong"] == 1
    assert panel.poll_keys() == []


def test_a_frame_cut_off_by_silence_is_dropped(link):
    sim, panel = link
    wire = b"$KEY,200,up*%02X\n" % checksum(b"KEY,200,up")
    sim.inject(wire[:6])
    time.sleep(0.7)  # longer than the 0.5 s frame timeout
    sim.inject(wire[6:])
    wait_until(lambda: panel.stats["truncated"] == 1)
    wait_until(lambda: panel.stats["noise_bytes"] == len(wire) - 6)
    assert panel.poll_keys() == []
    sim.inject(wire)
    assert collect_keys(panel, 1) == ["up"]


def test_repeated_key_frames_are_delivered_once(link):
    sim, panel = link
    sim.sim_ignore_acks = True  # the panel keeps repeating, as if every ACK were lost
    sim.press("stop")
    wait_until(lambda: panel.stats["duplicate_keys"] >= 2)
    sim.sim_ignore_acks = False
    wait_until(lambda: sim.pending == [])
    assert collect_keys(panel, 1) == ["stop"]
    time.sleep(0.05)
    assert panel.poll_keys() == []


def test_on_key_callback_sees_estop_without_polling(link):
    sim, panel = link
    seen = []
    panel.on_key = seen.append
    sim.press("estop")
    wait_until(lambda: seen == [KeyEvent("estop")])


def test_rebooted_panel_gets_its_display_back(link):
    sim, panel = link
    panel.show(["Scanning", "view 5/72"])
    panel.set_led("green")
    wait_until(lambda: sim.lcd_lines()[1].startswith("view 5/72"))
    leds_before = sum(isinstance(f, Led) for f in sim.received)
    sim.reboot()  # blank LCD, LED off; the driver must send everything again
    wait_until(lambda: sum(isinstance(f, Led) for f in sim.received) > leds_before)
    # each line is its own frame: wait for both (under load line 2 came after line 1 and the LED)
    wait_until(lambda: sim.lcd_lines()[0].startswith("Scanning") and sim.led == "green"
               and sim.lcd_lines()[1].startswith("view 5/72"))
    sim.press("ok")  # seq 0 again after the reboot: not mistaken for a repeat
    assert collect_keys(panel, 1) == ["ok"]


def test_link_state_follows_the_panel_heartbeat():
    clock = VirtualClock()
    sim = SimulatedPanel(clock, heartbeat_s=1.0).start()
    panel = SerialFrontPanel(sim.url, clock, link_timeout_s=3.0)
    try:
        panel.open()
        wait_until(lambda: panel.connected)
        for _ in range(6):  # 6 s pass; heartbeats keep the link up (timeout 3 s)
            before = panel.stats["ok"]
            clock.advance(1.0)
            wait_until(lambda: panel.stats["ok"] > before)
        assert panel.connected
        sim.sim_mute = True
        clock.advance(3.5)
        wait_until(lambda: not panel.connected)
        sim.sim_mute = False
        clock.advance(1.0)
        wait_until(lambda: panel.connected)
    finally:
        panel.close()
        sim.close()


def test_unopened_or_bad_port_is_a_link_error():
    panel = SerialFrontPanel("/dev/does-not-exist-panel", RealClock())
    with pytest.raises(PanelLinkError, match="does-not-exist-panel"):
        panel.open()
    with pytest.raises(PanelLinkError, match="not open"):
        panel.show(["x"])
    with pytest.raises(ValueError, match="5x20"):
        SerialFrontPanel("loop://", RealClock(), lines=5)


def test_loop_url_echo_is_handled():
    """On loop:// the driver hears its own frames: they are valid but not keys."""
    panel = SerialFrontPanel("loop://", RealClock())
    with panel:
        panel.show(["echo"])
        wait_until(lambda: panel.stats["ok"] >= 4)
        assert panel.poll_keys() == [] and panel.reader.rejected == 0


def test_unplugged_panel_is_reconnected_and_redrawn(tmp_path):
    """The station opens a stable name (like /dev/serial/by-id/...); the adapter is
    unplugged, then a panel comes back under the same name."""
    clock = RealClock()
    first = SimulatedPanel(clock).start()
    by_id = tmp_path / "usb-panel"
    by_id.symlink_to(first.url)
    panel = SerialFrontPanel(str(by_id), clock, reopen_s=0.05)
    second = None
    try:
        panel.open()
        wait_until(lambda: panel.hello is not None)
        panel.show(["Ready", "P00123"])
        panel.set_led("green")
        wait_until(lambda: first.led == "green")
        first.close()  # unplugged
        wait_until(lambda: panel.stats["read_errors"] >= 1)
        with pytest.raises(PanelLinkError, match="is down"):
            panel.beep()
        assert panel.poll_keys() == []
        second = SimulatedPanel(clock).start()  # plugged back in
        by_id.unlink()
        by_id.symlink_to(second.url)
        wait_until(lambda: panel.stats["reconnects"] == 1)
        wait_until(lambda: second.lcd_lines()[:2] == ["Ready".ljust(20), "P00123".ljust(20)]
                   and second.led == "green")
        second.press("start")
        assert collect_keys(panel, 1) == ["start"]
    finally:
        panel.close()
        first.close()
        if second is not None:
            second.close()
