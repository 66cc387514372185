import threading

import pytest

from station.clock import RealClock, VirtualClock


def test_virtual_clock_moves_only_on_sleep():
    c = VirtualClock(start=5.0)
    assert c.now() == 5.0
    c.sleep(2.5)
    assert c.now() == 7.5
    with pytest.raises(ValueError):
        c.advance(-1)


def test_virtual_clock_is_thread_safe():
    c = VirtualClock(start=0.0)
    threads = [threading.Thread(target=lambda: [c.sleep(0.001) for _ in range(1000)]) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert c.now() == pytest.approx(4.0)


def test_real_clock_is_monotonic():
    c = RealClock()
    a = c.now()
    c.sleep(0.01)
    assert c.now() - a >= 0.009
