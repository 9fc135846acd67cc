"""The grbl twin byte for byte over a real pty: line endings, realtime bytes, codes, banner, alarms."""

import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from drivers.grbl.protocol import BANNER
from drivers.sim.clock import ManualClock
from drivers.sim.linear_twin import GrblTwin, make_standalone_twin
from drivers.sim.transport import TwinEndpoint
from tests.drivers.linear.rig import Traffic
from tests.waiting import wait_for

BANNER_BYTES = b"\r\n" + BANNER.encode() + b"\r\n"
UNLOCK_MSG = b"[MSG:'$H'|'$X' to unlock]\r\n"


@pytest.fixture
def wire():
    clock = ManualClock()
    twin = make_standalone_twin(0, clock)
    traffic = Traffic(twin)
    with TwinEndpoint(twin) as endpoint:
        # a read of N bytes returns once they are in: the timeout only bounds a twin that never answers
        port = serial.serial_for_url(endpoint.url, baudrate=115200, timeout=10.0)
        port.twin, port.clock, port.traffic = twin, clock, traffic
        # Opening a pty flushes what the twin printed before: power it up again, now that we listen.
        # Two polls since the start: the first power-up banner has been written, so the flush takes it.
        wait_for(lambda: traffic.polls >= 2, 10.0, "the twin's first two polls (the power-up banner written)")
        port.reset_input_buffer()
        twin.power_cycle()
        port.power_up = port.read(len(BANNER_BYTES + UNLOCK_MSG))
        yield port
        port.close()


def collect(port, *, first_byte_s: float = 1.0, quiet_s: float = 0.05) -> bytes:
    """What the twin sends: wait for a first byte, then read until the line goes quiet."""
    port.timeout = first_byte_s
    out = bytearray(port.read(1))
    if out:
        port.timeout = quiet_s
        while chunk := port.read(max(1, port.in_waiting)):
            out += chunk
    port.timeout = 10.0
    return bytes(out)


def advance(port, seconds: float) -> None:
    """Advance the twin's ManualClock and wait until its poll loop has acted on the new time."""
    port.clock.advance_s(seconds)
    port.traffic.wait_polls(2)


def ask(port, data: bytes, *, first_byte_s: float = 1.0) -> bytes:
    port.reset_input_buffer()
    port.write(data)
    return collect(port, first_byte_s=first_byte_s)


def test_power_up_banner_then_alarm_until_unlocked(wire):
    assert wire.power_up == BANNER_BYTES + UNLOCK_MSG
    assert ask(wire, b"?") == b"<Alarm|MPos:0.000,0.000,0.000,0.000|FS:0,0>\r\n"
    assert ask(wire, b"G1 X1 F100\r") == b"error:9\r\n"
    assert ask(wire, b"$X\r") == b"[MSG:Caution: Unlocked]\r\nok\r\n"
    assert ask(wire, b"?").startswith(b"<Idle|")


@pytest.mark.parametrize("ending", [b"\r", b"\n", b"\r\n"])
def test_cr_lf_and_crlf_each_end_one_line(wire, ending):
    ask(wire, b"$X\r")
    assert ask(wire, b"G90" + ending + b"G21" + ending) == b"ok\r\nok\r\n"


@pytest.mark.parametrize("line, reply", [
    (b"", b"ok"),
    (b"G90", b"ok"),
    (b"G91", b"ok"),
    (b"G1 X5", b"error:22"),          # no feed yet
    (b"G2 X1 Y1", b"error:20"),
    (b"G20", b"error:20"),            # inches are not in the subset
    (b"M3", b"error:20"),
    (b"G1 X1 X2 F100", b"error:25"),
    (b"G1 X F100", b"error:2"),
    (b"1 X2", b"error:1"),
    (b"G0 G1 X1", b"error:21"),
    (b"G1 X1 F-5", b"error:4"),
    (b"$Q", b"error:3"),
    (b"$100=5", b"error:3"),
    (b"X" * 300, b"error:11"),
    (b"g1 x1.5 (comment) f600 ; tail", b"ok"),
])
def test_line_replies(wire, line, reply):
    ask(wire, b"$X\r")
    assert ask(wire, line + b"\r") == reply + b"\r\n"


def test_realtime_status_inside_a_line_does_not_break_it(wire):
    ask(wire, b"$X\r")
    out = ask(wire, b"G1 X1?0 F600\r")
    assert out.startswith(b"<Idle|") and out.endswith(b">\r\nok\r\n")
    advance(wire, 5.0)
    assert ask(wire, b"?").startswith(b"<Idle|MPos:10.000,0.000,0.000,0.000")


def test_g91_moves_relative_and_g0_at_the_max_rate(wire):
    ask(wire, b"$X\r")
    assert ask(wire, b"G91 G0 Y10\r") == b"ok\r\n"
    assert ask(wire, b"G0 Y10\r") == b"ok\r\n"            # queued behind the first
    advance(wire, 0.25)
    assert ask(wire, b"?").startswith(b"<Run|")
    advance(wire, 5.0)
    assert ask(wire, b"?").startswith(b"<Idle|MPos:0.000,20.000,0.000,0.000")


def test_homing_answers_ok_when_the_cycle_ends(wire):
    assert ask(wire, b"$HY\r", first_byte_s=0.1) == b""
    assert ask(wire, b"?").startswith(b"<Home|")
    assert ask(wire, b"G1 X1 F10\r") == b"error:8"  + b"\r\n"
    wire.clock.advance_s(30.0)
    assert collect(wire) == b"ok\r\n"
    assert ask(wire, b"?") == b"<Idle|MPos:0.000,0.000,0.000,0.000|FS:0,0|Hs:Y>\r\n"


def test_feed_hold_resume_and_states(wire):
    ask(wire, b"$X\r")
    ask(wire, b"G1 Z100 F600\r")
    wire.clock.advance_s(1.0)
    assert ask(wire, b"!?").startswith(b"<Hold:1|")
    advance(wire, 1.0)
    assert ask(wire, b"?").startswith(b"<Hold:0|")
    assert ask(wire, b"~?").startswith(b"<Run|")


def test_soft_reset_mid_move_alarm_3_then_banner(wire):
    ask(wire, b"$X\r")
    ask(wire, b"G1 A100 F600\r")
    wire.clock.advance_s(1.0)
    assert ask(wire, b"\x18") == b"ALARM:3\r\n" + BANNER_BYTES + b"[MSG:'$H'|'$X' to unlock]\r\n"
    assert ask(wire, b"?").startswith(b"<Alarm|")


def test_soft_reset_idle_banner_only(wire):
    ask(wire, b"$X\r")
    assert ask(wire, b"\x18") == BANNER_BYTES
    assert ask(wire, b"G1 X1\r") == b"error:22\r\n"     # the parser state was reset: feed undefined


def test_soft_limit_is_a_critical_alarm_until_reset(wire):
    ask(wire, b"$X\r")
    assert ask(wire, b"G1 X161 F600\r") == b"ALARM:2\r\n[MSG:Reset to continue]\r\n"
    assert ask(wire, b"$X\r") == b"error:9\r\n"
    ask(wire, b"\x18")
    assert ask(wire, b"$X\r") == b"[MSG:Caution: Unlocked]\r\nok\r\n"


def test_hard_limit_pushes_alarm_1_while_moving(wire):
    ask(wire, b"$X\r$20=0\r")
    ask(wire, b"G0 X200\r")            # power-up offset 40 mm: the far switch is at 123 mm counted
    wire.clock.advance_s(10.0)
    assert collect(wire) == b"ALARM:1\r\n[MSG:Reset to continue]\r\n"
    report = ask(wire, b"?").decode()
    # Stopped on the switch: 163 mm true, less the 40 mm power-up offset and this move's error.
    assert report.startswith("<Alarm|MPos:") and "Pn:X" in report
    assert float(report.split("MPos:")[1].split(",")[0]) == pytest.approx(123.0, abs=1.0)


def test_settings_and_build_info(wire):
    out = ask(wire, b"$$\r")
    assert out.startswith(b"$20=1\r\n$21=1\r\n$22=1\r\n") and b"$130=160.000" in out and out.endswith(b"ok\r\n")
    assert ask(wire, b"$I\r").endswith(b"ok\r\n")
    assert ask(wire, b"$21=2\r") == b"error:2\r\n"


def test_socket_listen_and_connection_lost_keeps_the_machine():
    clock = ManualClock()
    twin = GrblTwin(make_standalone_twin(1, clock).physics, clock, homing_lock=False)
    traffic = Traffic(twin)
    with TwinEndpoint(twin, listen="socket://127.0.0.1:0") as endpoint:
        port = serial.serial_for_url(endpoint.url, timeout=10.0)  # a read returns once its bytes are in
        # pyserial's socket open() flushes what already came in, which can be the power-up banner the
        # twin sent the moment it accepted: let that poll finish, drop it, and power up again now.
        traffic.wait_polls(2)
        port.reset_input_buffer()
        twin.power_cycle()
        assert port.read(len(BANNER_BYTES)) == BANNER_BYTES      # no homing lock: Idle at power-up
        traffic.wait_polls(2)                                    # a whole poll after the banner...
        assert not port.in_waiting                               # ...sent nothing more
        port.write(b"G1 X")                                      # half a line, then the link goes
        wait_for(lambda: traffic.received >= 4, 10.0, "the twin to receive the half line")
        port.close()
        wait_for(lambda: traffic.lost >= 1, 10.0, "the twin to notice the lost connection")
        port = serial.serial_for_url(endpoint.url, timeout=10.0)  # a read returns once its bytes are in
        port.write(b"G1 X2 F100\r")
        assert port.read(4) == b"ok\r\n"                         # the half line was forgotten
        port.close()


def test_power_cycle_forgets_the_position_but_not_the_arm(wire):
    ask(wire, b"$X\r")
    ask(wire, b"G0 X50\r")
    advance(wire, 5.0)
    true_before = wire.twin.physics.positions_mm(wire.clock.now_s())
    wire.reset_input_buffer()
    wire.twin.power_cycle()
    assert wire.read(len(BANNER_BYTES + UNLOCK_MSG)) == BANNER_BYTES + UNLOCK_MSG
    assert ask(wire, b"?").startswith(b"<Alarm|MPos:0.000,0.000,0.000,0.000")
    assert (wire.twin.physics.positions_mm(wire.clock.now_s()) == true_before).all()


@given(chunks=st.lists(st.binary(max_size=40) | st.sampled_from(
    [b"$X\r", b"$H\r", b"G1 X10 F500\r", b"G0 A200\r", b"!", b"~", b"?", b"\x18", b"$20=0\r", b"G91\r"]), max_size=25),
    steps=st.lists(st.floats(0.0, 3.0), min_size=25, max_size=25))
def test_any_bytes_get_an_answer_never_an_exception(chunks, steps):
    clock = ManualClock()
    twin = make_standalone_twin(0, clock)
    for chunk, step in zip(chunks, steps):
        out = twin.data_received(chunk) + twin.poll()
        assert isinstance(out, bytes)
        clock.advance_s(step)
    assert twin.state in ("Idle", "Run", "Hold", "Home", "Alarm")
    assert twin.data_received(b"?").rstrip().split(b"\r\n")[-1].startswith(b"<")
