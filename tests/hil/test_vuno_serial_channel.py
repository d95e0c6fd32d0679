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
