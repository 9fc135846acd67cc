"""The twin's side of the exchange, fed bytes directly (no port): handshakes, 'F', resync."""

from drivers.epos import objects as od
from drivers.epos.frames import answer_frame, decode_frame, parse_answer, read_object_request, write_object_request
from drivers.sim.clock import ManualClock
from drivers.sim.epos_twin import EposFault, EposTwin, make_axis_twin
from drivers.sim.servo_physics import ServoAxisPhysics


class SteppedLinkClock(ManualClock):
    """A ManualClock that is also the link's clock: the twin's frame and mute timeouts run on it, so a
    test steps the host's pauses (`advance_s`) instead of sleeping through them."""

    def link_clock(self):
        return self


def make_twin():
    return EposTwin(ServoAxisPhysics(0, 0, initial_angle_rad=0.0), SteppedLinkClock(), node_id=1, rng=0)


def exchange(twin, frame_bytes):
    """Play the host's side by hand; return the answer frame's bytes."""
    assert twin.data_received(frame_bytes[:1]) == b"O"
    assert twin.data_received(frame_bytes[1:]) == b"O\x00"
    rest = twin.data_received(b"O")
    assert twin.data_received(b"O") == b""
    return b"\x00" + rest


def test_read_statusword_answer_is_a_valid_frame_with_the_state_bits():
    twin = make_twin()
    answer = parse_answer(decode_frame(exchange(twin, read_object_request(1, 0x6041).encode())))
    assert answer.error_code == 0
    assert od.state_from_statusword(answer.value) is od.ServoState.SWITCH_ON_DISABLED
    assert answer.value & od.SW_TARGET_REACHED and not answer.value & od.SW_HOMED


def test_bad_crc_from_the_host_gets_F_and_the_request_is_not_applied():
    twin = make_twin()
    frame = bytearray(write_object_request(1, 0x6040, 0, od.CMD_SHUTDOWN).encode())
    frame[-1] ^= 0xFF
    assert twin.data_received(bytes(frame[:1])) == b"O"
    assert twin.data_received(bytes(frame[1:])) == b"F"
    assert twin.state is od.ServoState.SWITCH_ON_DISABLED
    # and the next, good, request is served normally
    exchange(twin, write_object_request(1, 0x6040, 0, od.CMD_SHUTDOWN).encode())
    assert twin.state is od.ServoState.READY_TO_SWITCH_ON


def test_unknown_opcode_gets_F_and_stray_handshakes_are_ignored():
    twin = make_twin()
    assert twin.data_received(b"\x20") == b"F"
    assert twin.data_received(b"OF") == b""


def test_a_half_frame_is_dropped_after_the_frame_timeout():
    twin = make_twin()
    frame = read_object_request(1, 0x6041).encode()
    assert twin.data_received(frame[:1]) == b"O"
    twin.data_received(frame[1:4])  # the host gives up half way
    twin.clock.advance_s(EposTwin.FRAME_TIMEOUT_S * 2)
    assert parse_answer(decode_frame(exchange(twin, frame))).error_code == 0


def test_wrong_node_id_is_refused_with_its_error_code():
    twin = make_twin()
    answer = parse_answer(decode_frame(exchange(twin, read_object_request(5, 0x6041).encode())))
    assert answer.error_code == od.ERR_NODE_ID


def test_bad_crc_fault_corrupts_only_the_answer_crc():
    twin = make_twin()
    twin.inject(EposFault.BAD_CRC)
    frame = read_object_request(1, 0x6064).encode()
    raw = exchange(twin, frame)
    good = answer_frame(0, 0).encode()
    assert raw[:-2] == good[:-2] and raw[-2:] != good[-2:]


def test_position_limits_refuse_out_of_range_targets():
    twin = make_twin()
    exchange(twin, write_object_request(1, *od.MAX_POSITION_LIMIT, 1000).encode())
    answer = parse_answer(decode_frame(exchange(twin, write_object_request(1, *od.TARGET_POSITION, 1001).encode())))
    assert answer.error_code == od.ERR_VALUE_RANGE


def test_axis_twins_carry_their_axis_error_model():
    import math

    from drivers.sim.servo_physics import TABLE_5_2_MEAN_ERROR_DEG, TABLE_5_3_BACKLASH_DEG

    twins = [make_axis_twin(i, 0, ManualClock()) for i in range(4)]
    for i, twin in enumerate(twins):
        assert twin.physics.axis_index == i
        assert twin.physics.error_mean_rad == math.radians(TABLE_5_2_MEAN_ERROR_DEG[i])
        assert twin.physics.backlash_rad == math.radians(TABLE_5_3_BACKLASH_DEG[i])
    assert twins[0].physics.angle_rad(0.0) != twins[1].physics.angle_rad(0.0)  # independent seeds


def test_a_frame_body_late_by_a_loaded_host_is_still_served():
    """A host thread descheduled for 100 ms between the opcode's 'O' and the body must not lose the frame."""
    twin = make_twin()
    frame = read_object_request(1, 0x6041).encode()
    assert twin.data_received(frame[:1]) == b"O"
    twin.clock.advance_s(0.1)
    twin.data_received(frame[1:3])
    twin.clock.advance_s(0.1)
    assert twin.data_received(frame[3:]) == b"O\x00"  # the whole frame arrived and was accepted
    twin.clock.advance_s(0.1)
    rest = twin.data_received(b"O")
    assert parse_answer(decode_frame(b"\x00" + rest)).error_code == 0
    assert EposTwin.MUTE_TIMEOUT_S < 0.09 < EposTwin.FRAME_TIMEOUT_S
