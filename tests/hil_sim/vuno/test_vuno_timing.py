"""The virtual UNO timed as the ATmega328P datasheet gives it (docs/vuno.md "Timing as on the chip"), in
cycles on the simulated AVR: the TWI master clocked by TWBR and TWPS with the datasheet's status codes,
UART frames of start + data + parity + stop bits, and the 4-cycle interrupt response."""
import pytest

from hil_sim.vuno import VirtualUno

pytestmark = pytest.mark.vuno

F_CPU = 16_000_000
SAMPLE = (1000, -2000, 16384, -1234, 131, -262, 32767)
# A 14-byte MPU6050 burst in SCL periods: START 1/2, SLA+W 9, register pointer 9, repeated START 3/2,
# SLA+R 9, 14 data bytes 9 each, STOP 1 (twi.c gives the conditions' half periods).
BURST_PERIODS = 0.5 + 9 + 9 + 1.5 + 9 + 14 * 9 + 1


def scl_period(twbr, twps):
    """CPU cycles per SCL period: SCL = F_CPU / (16 + 2 TWBR 4^TWPS) (datasheet "Bit Rate Generator Unit")."""
    return 16 + 2 * twbr * 4 ** twps


def serial_lines(uno, n, step=20_000, limit=400):
    """Run until the fixture has printed n lines on the simulated-time serial channel."""
    buf = b""
    for _ in range(limit):
        uno.run_cycles(step)
        buf += uno.serial_recv().data
        if buf.count(b"\n") >= n:
            break
    return buf.decode().splitlines()


def statuses(line):
    assert line.startswith("st "), line
    return [int(x, 16) for x in line.split()[1:]]


@pytest.mark.parametrize("twbr,twps", [(12, 0), (72, 0), (18, 1), (2, 2)],
                         ids=["400kHz", "100kHz", "100kHz-prescaler4", "200kHz-prescaler16"])
def test_twi_burst_cycles_and_status_codes(firmware, twbr, twps):
    period = scl_period(twbr, twps)
    formula = BURST_PERIODS * period                 # 6,240 cycles at 400 kHz, 24,960 at 100 kHz
    with VirtualUno(firmware("twi_timing")) as uno:
        uno.serial_on()
        uno.set_imu(*SAMPLE)
        uno.run_cycles(20_000)
        uno.serial_send(bytes([ord("b"), twbr, twps]))
        st, data, busy = serial_lines(uno, 3)
        bus = uno.twi_stats()
        region = uno.profile()["regions"]["1"]
    # TWSR holds the datasheet's code from the moment TWINT is set
    assert statuses(st) == [0x08, 0x18, 0x28, 0x10, 0x40] + [0x50] * 13 + [0x58]
    raw = bytes.fromhex(data.split()[1])
    assert tuple(int.from_bytes(raw[i:i + 2], "big", signed=True) for i in range(0, 14, 2)) == SAMPLE
    # right after a TWCR write that starts a START or a byte: TWINT clear, TWSR 0xF8 (no status yet)
    b = bytes.fromhex(busy.split()[1])
    assert [b[0] & 0xF8, b[1], b[2] & 0xF8, b[3]] == [0xF8, 0, 0xF8, 0]
    assert bus["scl_period"] == period
    # the bus: the datasheet's periods (within 1 %; the model is exact)
    assert abs(bus["last_bus_cycles"] - formula) <= 0.01 * formula
    # the transaction is bus time plus the program's response with SCL held low (TWINT set) ...
    assert bus["last_cycles"] == bus["last_bus_cycles"] + bus["last_held_cycles"]
    # ... and the AVR's own clock (GPIOR0 region 1: from before the START write to TWSTO clear) agrees
    avr = region["max"]
    assert 0 <= avr - bus["last_cycles"] <= 15
    assert abs((avr - bus["last_held_cycles"]) - formula) <= 0.01 * formula
    print(f"\nTWBR {twbr} TWPS {twps}: SCL {F_CPU / period / 1000:g} kHz, burst {avr} cycles on the AVR = "
          f"bus {bus['last_bus_cycles']} (formula {formula:g}) + program {bus['last_held_cycles']} with SCL held")


def test_twi_nack_status_codes(firmware):
    with VirtualUno(firmware("twi_timing")) as uno:
        uno.serial_on()
        uno.run_cycles(20_000)
        uno.serial_send(b"w")
        assert statuses(serial_lines(uno, 1)[0]) == [0x08, 0x20, 0x30]   # SLA+W NACK, data NACK
        uno.serial_send(b"r")
        assert statuses(serial_lines(uno, 1)[0]) == [0x08, 0x48]         # SLA+R NACK
        uno.mpu_fault("absent")
        uno.serial_send(bytes([ord("b"), 12, 0]))
        got = statuses(serial_lines(uno, 3)[0])
        assert got[:5] == [0x08, 0x20, 0x30, 0x10, 0x48]                  # the MPU6050 does not answer
        assert uno.twi_stats()["nacks"] >= 5


U2X = 0x02
FORMATS = [  # name, UBRR0L, UCSR0A, UCSZ02, UCSR0C, bits per frame, cycles per bit
    ("500000-8N1", 3, U2X, 0, 0x06, 10, 32),      # the link's format
    ("115200-8N1", 16, U2X, 0, 0x06, 10, 136),
    ("115200-8E2", 16, U2X, 0, 0x2E, 12, 136),    # UPM01 even parity, USBS0 2 stop bits
    ("250000-7N1", 3, 0, 0, 0x04, 9, 64),         # no U2X: 16 cycles per UBRR step
    ("500000-9N1", 3, U2X, 1, 0x06, 11, 32),
    ("500000-5O1", 3, U2X, 0, 0x30, 8, 32),       # UPM0 odd parity, 5 data bits
]


@pytest.mark.parametrize("name,ubrr,ucsra,ucsz2,ucsrc,bits,bit_cycles", FORMATS, ids=[f[0] for f in FORMATS])
def test_uart_frame_cycles(firmware, name, ubrr, ucsra, ucsz2, ucsrc, bits, bit_cycles):
    frame = bits * bit_cycles   # 1 start + data + parity + stop bits
    n = 40
    with VirtualUno(firmware("uart_frames")) as uno:
        uno.serial_on()
        uno.run_cycles(20_000)
        # transmit: the AVR writes n bytes 0x00 as fast as UDRE0 allows; the vuno stamps each one's end
        uno.serial_send(bytes([ord("t"), ubrr, ucsra, ucsz2, ucsrc, n]))
        stamps = []
        for _ in range(200):
            uno.run_cycles(20_000)
            out = uno.serial_recv()
            stamps += out.delimiter_cycles
            if out.data.endswith(b"t\n"):
                break
        assert len(stamps) == n
        gaps = [b - a for a, b in zip(stamps, stamps[1:])]
        assert all(abs(g - frame) <= 3 for g in gaps), gaps       # back to back: UDR0 is double-buffered
        assert abs((stamps[-1] - stamps[0]) / (n - 1) - frame) <= 0.01 * frame
        # receive: n bytes sent at once reach the AVR one frame apart (region 2: first to last)
        uno.serial_send(bytes([ord("r"), ubrr, ucsra, ucsz2, ucsrc, n]))
        assert serial_lines(uno, 1, step=5_000) == ["r"]
        data = bytes(range(1, n + 1))
        uno.serial_send(data)
        assert serial_lines(uno, 1)[0] == f"r {sum(data) & 0xff:02x}"
        rx = uno.profile()["regions"]["2"]["max"]
        assert abs(rx / (n - 1) - frame) <= 0.01 * frame
    print(f"\n{name}: frame {frame} cycles; sent {(stamps[-1] - stamps[0]) / (n - 1):.2f}, "
          f"received {rx / (n - 1):.2f} per byte")


def test_uart_receive_overrun(firmware):
    """The receive buffer holds 2 bytes and the shift register a third: a program that does not read
    loses the rest (DOR0), as on the chip; simavr's own 64-byte FIFO never did."""
    with VirtualUno(firmware("uart_frames")) as uno:
        uno.serial_on()
        uno.run_cycles(20_000)
        uno.serial_send(b"o")
        uno.run_cycles(5_000)
        uno.serial_send(bytes(range(1, 11)))   # 10 bytes while the AVR is not reading (8 ms)
        assert serial_lines(uno, 1, limit=2000) == ["o 03 01020a dor"]  # the first two and the last
        assert uno.uart_status()["rx_overruns"] == 7


def test_interrupt_response_four_cycles(firmware):
    with VirtualUno(firmware("isr_entry")) as uno:
        uno.run_cycles(5_000)
        region = uno.profile()["regions"]["3"]
    # sei 1, two nops (simavr 1.6 runs two instructions after SEI before a pending interrupt, the chip
    # one), response 4, jmp 3, push 2, ldi 1
    assert region["count"] == 1 and region["max"] == 1 + 2 + 4 + 3 + 2 + 1
