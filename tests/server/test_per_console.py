"""server.per_console.one_per_console: one helper per console, even when requests race for it."""

from __future__ import annotations

import threading
from types import SimpleNamespace

from server.per_console import one_per_console
from tests.waiting import wait_for

THREADS = 8


class Watched(SimpleNamespace):
    """Services that count how often `slow` is looked up (one_per_console's first check reads it)."""

    def __init__(self) -> None:
        super().__init__()
        object.__setattr__(self, "_reads", [])

    def __getattribute__(self, name: str):
        if name == "slow":
            object.__getattribute__(self, "_reads").append(threading.get_ident())
        return super().__getattribute__(name)

    def reads(self) -> int:
        return len(object.__getattribute__(self, "_reads"))


class Slow:
    made = 0

    def __init__(self, services) -> None:
        if isinstance(services, Watched):
            # while this one is being made, every other thread has arrived and found no helper: the maker
            # read `slow` twice (first check, then under the lock), each of the others once
            wait_for(lambda: services.reads() >= 2 + (THREADS - 1), 30.0,
                     f"the other {THREADS - 1} threads to find no helper while it is being made")
        Slow.made += 1
        self.services = services


def test_one_helper_per_console_under_concurrent_first_use():
    Slow.made = 0
    services = Watched()
    found: list[object] = []
    threads = [threading.Thread(target=lambda: found.append(one_per_console(services, "slow", Slow)))
               for _ in range(THREADS)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert Slow.made == 1
    assert len(found) == THREADS and all(f is services.slow for f in found)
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
