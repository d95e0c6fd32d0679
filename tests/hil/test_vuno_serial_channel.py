"""The virtual UNO's simulated-time serial channel (docs/vuno.md: serial on / send / recv, run N delim),
with the uno_hil firmware: frames in at a given cycle, frames out with the cycle of their delimiter."""
import pytest

from bikectl.protocol import FrameDecoder, encode
from hil_sim.vuno import VirtualUno, VunoError

pytestmark = [pytest.mark.hil, pytest.mark.vuno]


def hello_round_trip(elf):
    with VirtualUno(elf) as uno:
        uno.serial_on()
        boot = uno.run_until_delimiter(16_000_000)          # VERSION after reset
        out = uno.serial_recv()
        assert out.data.endswith(b"\x00") and out.delimiter_cycles == (out.delimiter_cycles[0],)
        assert out.delimiter_cycles[0] <= boot.cycles <= out.delimiter_cycles[0] + 4   # stopped at once
        (version,) = FrameDecoder().feed(out.data)
        assert version.name == "VERSION" and version.nonce == 0
        sent_at = uno.serial_send(encode("HELLO", seq=0, nonce=0xBEEF))
        uno.run_until_delimiter(160_000)
        reply = uno.serial_recv()
        (m,) = FrameDecoder().feed(reply.data)
        assert m.name == "VERSION" and m.nonce == 0xBEEF
        # the frame reached the firmware at the UART's pace: at least its bytes' time on the wire
        frame_cycles = len(encode("HELLO", seq=0, nonce=1)) * 10 * 32       # 32 cycles per bit at 500000 baud
        assert reply.delimiter_cycles[0] - sent_at > frame_cycles
        assert uno.serial_recv().data == b""                 # collected once
        return out.delimiter_cycles + reply.delimiter_cycles, sent_at


def test_frames_in_and_out_in_simulated_time_deterministic(hil_elf):
    assert hello_round_trip(hil_elf) == hello_round_trip(hil_elf)


def test_serial_channel_refuses_bad_use(hil_elf):
    with VirtualUno(hil_elf) as uno:
        with pytest.raises(VunoError, match="serial"):
            uno.command("serial send 00")                    # before `serial on`
        with pytest.raises(VunoError, match="delim"):
            uno.run_until_delimiter(1000)
        uno.serial_on()
        with pytest.raises(VunoError, match="hex"):
            uno.command("serial send 0g")
        with pytest.raises(VunoError, match="even"):
            uno.command("serial send 123")
        with pytest.raises(VunoError, match="2000"):
            uno.serial_send(b"\x01" * 2001)
        assert uno.run_cycles(1000).exit_code is None        # still running after the refusals


def _boot(uno):
    uno.serial_on()
    uno.run_until_delimiter(16_000_000)                      # VERSION after reset
    return uno.serial_recv()


def test_step_is_send_run_recv_in_one_round_trip(hil_elf):
    """`step N send HEX` (VirtualUno.exchange) does what serial send + run N + serial recv do, bit for bit,
    in one command: the HIL loop's one round trip per tick (docs/vuno.md)."""
    frames = [encode("HELLO", seq=i, nonce=0x1000 + i) for i in range(5)]
    with VirtualUno(hil_elf) as a, VirtualUno(hil_elf) as b:
        assert _boot(a) == _boot(b)
        for f in frames:
            a.serial_send(f)
            step_a = a.run_cycles(32_000)
            out_a = a.serial_recv()
            trips = b.round_trips
            step_b, out_b = b.exchange(32_000, send=f)
            assert b.round_trips == trips + 1
            assert (step_a, out_a) == (step_b, out_b)
            assert [m.nonce for m in FrameDecoder().feed(out_b.data)] == [FrameDecoder().feed(f)[0].nonce]
        step_a = a.run_until_delimiter(32_000)                 # nothing pending: runs the whole span
        step_b, out_b = b.exchange(32_000, until_delimiter=True)
        assert step_a == step_b and out_b.data == a.serial_recv().data == b""


def test_step_refuses_bad_parts_and_changes_nothing(hil_elf):
    with VirtualUno(hil_elf) as uno:
        with pytest.raises(VunoError, match="serial channel"):
            uno.exchange(100, send=b"\x01")                  # before `serial on`
        _boot(uno)
        before = uno.cycles()
        for line, msg in (("step", "positive cycle count"), ("step 0", "positive cycle count"),
                          ("step 10 imu 1 2 3", "7 int16"), ("step 10 imu 1 2 3 4 5 6 40000", "7 int16"),
                          ("step 10 enc x", "enc needs a count"), ("step 10 send", "send needs hex"),
                          ("step 10 send 0g", "not hex"), ("step 10 send 123", "even"), ("step 10 fast", "unknown part")):
            with pytest.raises(VunoError, match=msg):
                uno.command(line)
        assert uno.cycles() == before                        # refused: no time passed, nothing queued
        step, out = uno.exchange(1000, imu=(0, 0, 16384, 0, 0, 0, 0), encoder=3)
        assert step.exit_code is None and step.cycles >= before + 1000 and out.data == b""
