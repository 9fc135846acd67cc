"""server.per_console.one_per_console: one helper per console, even when requests race for it."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

from server.per_console import one_per_console


class Slow:
    made = 0

    def __init__(self, services) -> None:
        time.sleep(0.05)  # long enough for the other threads to arrive while this one is being made
        Slow.made += 1
        self.services = services


def test_one_helper_per_console_under_concurrent_first_use():
    Slow.made = 0
    services = SimpleNamespace()
    found: list[object] = []
    threads = [threading.Thread(target=lambda: found.append(one_per_console(services, "slow", Slow))) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(5)
    assert Slow.made == 1
    assert len(found) == 8 and all(f is services.slow for f in found)
    assert services.slow.services is services


def test_an_existing_helper_is_kept_and_each_console_has_its_own():
    kept = object()
    services = SimpleNamespace(slow=kept)
    assert one_per_console(services, "slow", Slow) is kept
    a, b = SimpleNamespace(slow=None), SimpleNamespace()
    assert one_per_console(a, "slow", Slow) is not one_per_console(b, "slow", Slow)


def test_making_one_helper_may_ask_for_another():
    services = SimpleNamespace()

    def outer(s):
        return ("outer", one_per_console(s, "inner", lambda _: "inner"))

    found: list[object] = []
    worker = threading.Thread(target=lambda: found.append(one_per_console(services, "outer", outer)), daemon=True)
    worker.start()
    worker.join(5)
    assert not worker.is_alive(), "making 'outer' deadlocked on the lock of 'inner'"
    assert found == [("outer", "inner")]
