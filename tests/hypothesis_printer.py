"""Hypothesis' own printer of failing examples, back from schemathesis (issue 18, "Fuzzing the API").

schemathesis (the test extra, for tests/server/api/test_schema_fuzz.py) registers a pytest plugin, so it
is imported into every pytest process of this venv, and on import it swaps Hypothesis' printer of a
failing example for one that prints nothing: every property test in the suite would then fail with
`Failing test case: test_x(x=,)`, its example lost. tests/conftest.py calls `restore()` at start-up.

The fuzz module needs schemathesis' printer while it runs (`schemathesis_printer()`): Hypothesis prints
each of schemathesis' hundreds of explicit cases, which with its own printer took that module from
~30 s to ~200 s of CPU (measured on this 2-core host). (schemathesis' other patch, 32 KiB buffers for
drawn data instead of 8 KiB, only lets examples be larger; it stays.)
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["restore", "schemathesis_printer"]

_replaced: dict[str, Any] = {}  # the printer found in hypothesis.core when restore() ran (schemathesis')


def restore() -> None:
    from hypothesis import core
    from hypothesis.vendor import pretty

    if core.RepresentationPrinter is not pretty.RepresentationPrinter:
        _replaced["printer"] = core.RepresentationPrinter
    core.RepresentationPrinter = pretty.RepresentationPrinter  # the one core.py imports from Hypothesis


@contextmanager
def schemathesis_printer() -> Iterator[None]:
    """schemathesis' printer (the one restore() took out) while the block runs, Hypothesis' after it."""
    from hypothesis import core

    before = core.RepresentationPrinter
    core.RepresentationPrinter = _replaced.get("printer", before)
    try:
        yield
    finally:
        core.RepresentationPrinter = before
