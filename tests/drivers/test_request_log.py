"""The twins' bounded request log (drivers/sim/request_log.py) against a list that keeps everything."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.sim.request_log import RequestLog


@given(keep=st.integers(1, 12), n=st.integers(0, 40), start=st.integers(-50, 50) | st.none(),
       stop=st.integers(-50, 50) | st.none(), step=st.integers(1, 4))
def test_a_slice_is_the_full_lists_slice_from_the_oldest_entry_kept(keep, n, start, stop, step):
    log: RequestLog[int] = RequestLog(keep)
    everything = list(range(n))
    for entry in everything:
        log.append(entry)
    assert len(log) == n
    assert list(log) == everything[-keep:] if n else list(log) == []
    assert log.first_kept == max(0, n - keep)
    expected = [e for e in everything[start:stop:step] if e >= log.first_kept]
    assert log[start:stop:step] == expected


@given(keep=st.integers(1, 12), n=st.integers(1, 40), index=st.integers(-45, 45))
def test_an_index_is_absolute_and_refuses_a_dropped_entry(keep, n, index):
    log: RequestLog[int] = RequestLog(keep)
    for entry in range(n):
        log.append(entry)
    position = index + n if index < 0 else index
    if max(0, n - keep) <= position < n:
        assert log[index] == position
    else:
        with pytest.raises(IndexError, match="keeps requests"):
            log[index]


def test_the_idiom_of_the_tests_counts_what_came_after():
    log: RequestLog[bytes] = RequestLog(3)
    for line in (b"GET", b"GET", b"GET", b"GET"):
        log.append(line)
    noted = len(log)
    log.append(b"MOVEL 1")
    log.append(b"STOP")
    assert log[noted:] == [b"MOVEL 1", b"STOP"]
    with pytest.raises(ValueError, match="keep"):
        RequestLog(0)
    with pytest.raises(ValueError, match="forwards"):
        log[::-1]
