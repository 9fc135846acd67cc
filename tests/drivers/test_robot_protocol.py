"""The robot line protocol's grammar: round trips, refusals, and NaN never formatted."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.robot_line import protocol as p

finite = st.floats(min_value=-5000, max_value=5000, allow_nan=False)
angles = st.floats(min_value=-180, max_value=180, allow_nan=False)
ids = st.integers(min_value=1, max_value=p.MAX_MOVE_ID)


@given(ids, st.tuples(finite, finite, finite), st.tuples(angles, angles, angles),
       st.one_of(st.floats(min_value=0.1, max_value=5000), st.sampled_from(p.SPEED_NAMES)))
def test_movel_round_trip_to_the_printed_precision(move_id, xyz, rpy, speed):
    line = p.format_request(p.MoveL(move_id, xyz, rpy, speed))
    assert line.endswith(b"\r\n") and len(line) <= p.MAX_LINE
    parsed = p.parse_request(line[:-2])
    assert parsed.move_id == move_id
    # half the last printed digit, plus the float error of the subtraction (0.0625 prints as 0.062, and
    # 0.0625 - 0.062 is a hair over 0.0005 in binary floating point)
    assert all(abs(a - b) <= 0.0005 + 1e-9 for a, b in zip(parsed.xyz_mm, xyz))
    assert all(abs(a - b) <= 0.00005 + 1e-9 for a, b in zip(parsed.rpy_deg, rpy))
    if isinstance(speed, str):
        assert parsed.speed == speed
    else:
        assert abs(parsed.speed - speed) <= 0.0005 + 1e-9


def test_movel_line_is_the_documented_text():
    line = p.format_request(p.MoveL(7, (1000.0, -25.5, 430.25), (0.0, -0.0, 90.0), 100.0))
    assert line == b"MOVEL 7 1000.000 -25.500 430.250 0.0000 0.0000 90.0000 100.000\r\n"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_never_formatted(bad):
    with pytest.raises(ValueError, match="not finite"):
        p.format_request(p.MoveL(1, (bad, 0.0, 0.0), (0.0, 0.0, 0.0), 100.0))
    with pytest.raises(ValueError, match="not finite"):
        p.format_request(p.MoveL(1, (0.0, 0.0, 0.0), (0.0, bad, 0.0), 100.0))
    with pytest.raises(ValueError):
        p.format_request(p.MoveL(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), bad))


@pytest.mark.parametrize("request_", [p.Ping(), p.GetPose(), p.GetIO(), p.Stop(), p.Reset(), p.Status(),
                                      p.SetIO(4, True), p.SetIO(0, False)])
def test_simple_requests_round_trip(request_):
    assert p.parse_request(p.format_request(request_)[:-2]) == request_


@pytest.mark.parametrize("reply", [p.Pong(), p.Ok(), p.Ok(12), p.PoseReply((1.5, -2.0, 3.0), (10.0, -20.0, 30.0)),
                                   p.IOReply(0b10101, 0b10), p.StateReply("MOVING", 4, None),
                                   p.StateReply("FAULT", 0, "FAULT"), p.Err("BUSY", "move 3 in progress"),
                                   p.EvtDone(9), p.EvtErr(9, "STOPPED")])
def test_replies_round_trip(reply):
    assert p.parse_reply(p.format_reply(reply)[:-2]) == reply


@pytest.mark.parametrize("line, code", [
    (b"", p.ERR_SYNTAX),
    (b"FLY 1 2 3", p.ERR_SYNTAX),
    (b"PING now", p.ERR_SYNTAX),
    (b"MOVEL 1 2 3", p.ERR_SYNTAX),
    (b"MOVEL 0 1 2 3 0 0 0 100", p.ERR_RANGE),
    (b"MOVEL x 1 2 3 0 0 0 100", p.ERR_RANGE),
    (b"MOVEL 1 nan 2 3 0 0 0 100", p.ERR_RANGE),
    (b"MOVEL 1 1 2 inf 0 0 0 100", p.ERR_RANGE),
    (b"MOVEL 1 1 2 3 0 0 0 -5", p.ERR_RANGE),
    (b"MOVEL 1 1 2 3 0 0 0 QUICK", p.ERR_RANGE),
    (b"SETIO 3 2", p.ERR_RANGE),
    (b"SETIO 40 1", p.ERR_RANGE),
    (b"SETIO 3", p.ERR_SYNTAX),
    (b"PI\xffNG", p.ERR_SYNTAX),
    (b"PING\x00", p.ERR_SYNTAX),
    (b"A" * 200, p.ERR_SYNTAX),
])
def test_malformed_requests_give_their_err_code(line, code):
    with pytest.raises(p.ProtocolSyntaxError) as caught:
        p.parse_request(line)
    assert caught.value.code == code


@pytest.mark.parametrize("line", [b"PONG!", b"OK 1 2", b"POSE 1 2 3", b"IO -1 0", b"EVT DONE", b"EVT ERR 3 bad code",
                                  b"\x15\xfe#@", b"STATE SLEEPING 0 -", b"pong"])
def test_garbled_replies_are_refused(line):
    with pytest.raises(p.ProtocolSyntaxError):
        p.parse_reply(line)
