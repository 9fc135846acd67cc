"""A twin's log of the requests it received, for benchmarks and tests, bounded in memory.

A console runs its simulated robot all day: the driver polls it tens of times a second, and a log
that kept every line grew the serve process without end (the soak bench: ~30 lines a second, some
260 MB a day). This keeps the newest `keep` entries but numbers every entry ever appended, so the
tests' idiom — note `len(log)`, act, then look at `log[noted:]` — keeps working: `len()` is the count
ever appended and indices are those absolute numbers. An index whose entry has been dropped raises
IndexError (a slice starts at the oldest entry kept).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from typing import Generic, TypeVar

__all__ = ["RequestLog"]

T = TypeVar("T")


class RequestLog(Generic[T]):
    def __init__(self, keep: int = 20_000) -> None:
        if keep < 1:
            raise ValueError(f"keep: expected at least 1 entry, got {keep}")
        self._entries: deque[T] = deque(maxlen=keep)
        self._total = 0

    def append(self, entry: T) -> None:
        self._entries.append(entry)
        self._total += 1

    @property
    def first_kept(self) -> int:
        """The absolute index of the oldest entry still kept."""
        return self._total - len(self._entries)

    def __len__(self) -> int:
        return self._total

    def __iter__(self) -> Iterator[T]:
        return iter(list(self._entries))  # a copy: the twin's thread may append meanwhile

    def __getitem__(self, index: int | slice) -> T | list[T]:
        kept = list(self._entries)
        first = self._total - len(kept)
        if isinstance(index, slice):
            start, stop, step = index.indices(self._total)
            if step < 1:
                raise ValueError("a slice of the request log goes forwards (step >= 1)")
            if start < first:  # the dropped part of the slice: from the oldest kept, keeping the stride
                start += -(-(first - start) // step) * step
            return [kept[i - first] for i in range(start, stop, step)]
        position = index + self._total if index < 0 else index
        if not first <= position < self._total:
            raise IndexError(f"request {index}: the log keeps requests {first}–{self._total - 1}")
        return kept[position - first]
