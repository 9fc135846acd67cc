"""What the driver writes on a real pty, byte for byte, including the handshakes."""

import serial

from drivers.epos import objects as od
from drivers.epos.driver import EposServo
from drivers.epos.frames import READY
from drivers.sim.transport import TwinEndpoint

O = bytes([READY])


def settle(rig):
    """Wait for the driver's last acknowledgement to reach the twin before looking at the record."""
    rig.settle()


def wire_of_request(frame_hex: str) -> bytes:
    """The driver's side of one exchange: the frame split by the twin's handshakes, then the
    driver's 'O' to the answer opcode and its 'O' acknowledging the answer."""
    frame = bytes.fromhex(frame_hex)
    return frame[:1] + frame[1:] + O + O


def test_read_statusword_on_the_wire(rig):
    settle(rig)
    rig.recorder.clear()
    rig.servo.read_object(0x6041)
    settle(rig)
    assert bytes(rig.recorder.from_driver) == wire_of_request("10 01 41 60 00 01 AB F0")
    # the twin: 'O' to the opcode, 'O' to the frame and the answer opcode 0x00, then the rest
    twin = bytes(rig.recorder.from_twin)
    assert twin[:3] == b"OO\x00" and len(twin) == 3 + 1 + 8 + 2


def test_controlword_and_target_writes_on_the_wire(rig):
    rig.servo.enable()  # a move start (0x003F) is refused unless the drive is enabled
    settle(rig)
    rig.recorder.clear()
    rig.servo.write_object(0x6040, 0, 0x000F)
    rig.servo.write_object(0x6040, 0, 0x003F)
    rig.servo.write_object(0x607A, 0, 100000)
    settle(rig)
    assert bytes(rig.recorder.from_driver) == (
        wire_of_request("11 03 40 60 00 01 0F 00 00 00 52 EF")
        + wire_of_request("11 03 40 60 00 01 3F 00 00 00 F7 2A")
        + wire_of_request("11 03 7A 60 00 01 A0 86 01 00 BC 3E")
    )


class ScriptedEpos:
    """A minimal peer that answers every request with one fixed answer frame."""

    def __init__(self, answer: bytes):
        self.answer = answer
        self.expect = "opcode"
        self.need = 0

    def data_received(self, data: bytes) -> bytes:
        out = b""
        for byte in data:
            if self.expect == "opcode":
                self.expect, out = "length", out + b"O"
            elif self.expect == "length":
                self.expect, self.need = "body", 2 * (byte + 1) + 2
            elif self.expect == "body":
                self.need -= 1
                if self.need == 0:
                    self.expect, out = "ready", out + b"O" + self.answer[:1]
            elif self.expect == "ready":
                self.expect, out = "ack", out + self.answer[1:]
            elif self.expect == "ack":
                self.expect = "opcode"
        return out

    def poll(self) -> bytes:
        return b""

    def connection_lost(self) -> None:
        pass


def test_driver_decodes_the_reference_answer_from_the_wire():
    with TwinEndpoint(ScriptedEpos(bytes.fromhex("00 03 00 00 00 00 37 02 00 00 19 80"))) as endpoint:
        port = serial.serial_for_url(endpoint.url, timeout=0.2)
        servo = EposServo(port, name="servo1")
        with servo:
            assert servo.read_object(0x6041) == 0x0237
            assert servo.last_known_state is od.state_from_statusword(0x0237)
