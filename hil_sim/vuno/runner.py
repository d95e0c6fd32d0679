"""Python side of the virtual UNO: starts the `vuno` binary (built by scripts/build_native.sh) and talks
to it over its command channel (one text line per command on stdin, one reply line on stdout).

Lockstep use by the HIL simulator::

    with VirtualUno("firmware.elf") as uno:          # lockstep by default: time moves only in run_cycles
        uno.set_imu(ax, ay, az, temp, gx, gy, gz)    # raw int16 register values of the MPU6050
        uno.set_encoder(count)                       # edges spread over the next run_cycles()
        step = uno.run_cycles(16000)                 # 1 ms of AVR time
        step.duty, step.direction, step.cycles

Free-running (`lockstep=False`) it behaves like a board behind `uno.port` (pyserial, avrdude).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

from bikectl import children

F_CPU = 16_000_000

# Exit codes of the vuno binary (docs/vuno.md).
EXIT_OK = 0
EXIT_USAGE = 1
EXIT_SIM_LIMIT = 3
EXIT_WALL_LIMIT = 4
EXIT_CRASH = 5
EXIT_BAD_ACCESS = 6
EXIT_MEANING = {
    EXIT_OK: "stopped (firmware slept with interrupts off, quit, signal or end of commands)",
    EXIT_USAGE: "usage or load error",
    EXIT_SIM_LIMIT: "simulated-time limit reached",
    EXIT_WALL_LIMIT: "wall-clock timeout",
    EXIT_CRASH: "the AVR crashed",
    EXIT_BAD_ACCESS: "invalid memory access by the AVR",
}

REPO_ROOT = Path(__file__).resolve().parents[2]
BUILD_DIR = Path(os.environ.get("VUNO_BUILD_DIR", REPO_ROOT / "build" / "vuno"))


class VunoError(RuntimeError):
    """The virtual UNO could not start, was given bad input, or ended unexpectedly."""


def binary_path() -> Path:
    """The vuno executable: $VUNO_BIN, else build/vuno/vuno."""
    p = Path(os.environ.get("VUNO_BIN", BUILD_DIR / "vuno"))
    if not p.is_file() or not os.access(p, os.X_OK):
        raise VunoError(f"virtual UNO binary not found at {p}: run scripts/build_native.sh")
    return p


def bootloader_path() -> Path:
    """Optiboot rebuilt from Debian's source (hil_sim/vuno/optiboot.sh)."""
    p = BUILD_DIR / "optiboot_atmega328.hex"
    if not p.is_file():
        raise VunoError(f"optiboot image not found at {p}: run scripts/build_native.sh")
    return p


@dataclass(frozen=True)
class Step:
    """State after run_cycles(): total AVR cycles since start, motor PWM duty (0..1), DIR pin, encoder
    position the vuno has produced, and the exit code if the AVR stopped during the step (else None).
    mean_duty: the signed duty (DIR 1: +) the pins held on average over the step, after motor_mean(True)
    (else None): what a motor saw during the step, where duty/direction are what the firmware left at its end."""
    cycles: int
    duty: float
    direction: int
    encoder: int
    exit_code: Optional[int]
    mean_duty: Optional[float] = None


@dataclass(frozen=True)
class SerialOutput:
    """Bytes the AVR sent on the serial channel, the total cycle of each 0x00 among them, and how many
    bytes the vuno had to drop since start because they were not collected (8 KiB buffer)."""
    data: bytes
    delimiter_cycles: tuple
    dropped: int


class VirtualUno:
    """One virtual UNO process. Use as a context manager; `port` is the pseudo-terminal path."""

    def __init__(self, firmware: Optional[os.PathLike | str] = None, *, bootloader: bool = False,
                 pty: Optional[os.PathLike | str] = None, flash_file: Optional[os.PathLike | str] = None,
                 eeprom_file: Optional[os.PathLike | str] = None, lockstep: bool = True,
                 realtime: bool = False, max_seconds: Optional[float] = None,
                 max_cycles: Optional[int] = None, wall_timeout: Optional[float] = None,
                 profile_json: Optional[os.PathLike | str] = None, who_am_i: int = 0x68,
                 imu_address: int = 0x68, swap_encoder: bool = False,
                 extra_args: Sequence[str] = (), start: bool = True):
        if firmware is None and not bootloader and flash_file is None:
            raise VunoError("nothing to run: give a firmware, bootloader=True or a flash_file")
        if firmware is not None and not Path(firmware).is_file():
            raise VunoError(f"firmware not found: {firmware}")
        if not 0 <= who_am_i <= 0xFF:
            raise VunoError(f"who_am_i must be a byte, got {who_am_i!r}")
        if not 0x08 <= imu_address <= 0x77:
            raise VunoError(f"imu_address must be a 7-bit I2C address 0x08..0x77, got {imu_address!r}")
        args = [str(binary_path())]
        if firmware is not None:
            args += ["--firmware", str(firmware)]
        if bootloader:
            args += ["--bootloader", str(bootloader_path())]
        for flag, value in (("--pty", pty), ("--flash-file", flash_file), ("--eeprom-file", eeprom_file),
                            ("--max-seconds", max_seconds), ("--max-cycles", max_cycles),
                            ("--wall-timeout", wall_timeout), ("--profile-json", profile_json)):
            if value is not None:
                args += [flag, str(value)]
        args += ["--who-am-i", hex(who_am_i)]
        if imu_address != 0x68:
            args += ["--imu-address", hex(imu_address)]
        if swap_encoder:
            args.append("--swap-encoder")
        args += ["--lockstep"] if lockstep else ["--control"]
        if realtime:
            args.append("--realtime")
        args += list(extra_args)
        self.args = args
        self.lockstep = lockstep
        self.port: Optional[str] = None
        self.returncode: Optional[int] = None
        self._proc: Optional[subprocess.Popen] = None
        self._stderr = None
        self.round_trips = 0      # writes to the command channel answered (each a wait for the simulator)
        if start:
            self.start()

    # -- process -------------------------------------------------------------------------------
    def start(self) -> "VirtualUno":
        # stderr goes to a file: a pipe nobody reads would block the simulator once full.
        self._stderr = tempfile.TemporaryFile(mode="w+")
        # bikectl.children: the simulator never outlives the process that started it (signals, exceptions)
        self._proc = children.popen(self.args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=self._stderr, text=True, bufsize=1)
        line = self._proc.stdout.readline()
        if not line:
            rc = self._proc.wait()
            raise VunoError(f"vuno did not start (exit {rc}): {self.stderr.strip()}")
        self.port = line.strip()
        return self

    @property
    def stderr(self) -> str:
        if self._stderr is None:
            return ""
        self._stderr.seek(0)
        return self._stderr.read()

    def __enter__(self) -> "VirtualUno":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def poll(self) -> Optional[int]:
        """Exit code if the process has ended, else None."""
        if self._proc is None:
            return self.returncode
        rc = self._proc.poll()
        if rc is not None:
            self.returncode = rc
        return rc

    def wait(self, timeout: Optional[float] = None) -> int:
        """Wait for the process to end by itself (a limit, or the firmware stopping)."""
        assert self._proc is not None
        try:
            self.returncode = self._proc.wait(timeout)
        except subprocess.TimeoutExpired as exc:
            raise VunoError(f"vuno still running after {timeout} s") from exc
        return self.returncode

    def close(self, timeout: float = 10.0) -> int:
        """End the run cleanly (flash/EEPROM saved, profile written) and return the exit code."""
        if self._proc is None:
            return self.returncode if self.returncode is not None else 0
        p = self._proc
        if p.poll() is None:
            if not self.lockstep:
                p.send_signal(2)   # free-running ends on SIGINT (before its stdin closes: the stop says "signal")
            try:
                if p.stdin and not p.stdin.closed:
                    p.stdin.close()  # lockstep: end of commands
            except BrokenPipeError:
                pass
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.returncode = p.returncode
        for f in (p.stdout, p.stdin):
            try:
                if f:
                    f.close()
            except (BrokenPipeError, OSError):
                pass
        self._proc = None
        return self.returncode

    # -- command channel -----------------------------------------------------------------------
    def _send(self, *lines: str) -> list[str]:
        p = self._proc
        if p is None or p.poll() is not None:
            raise VunoError(f"vuno is not running (exit {self.poll()}): {self.stderr.strip()[-500:]}")
        try:
            p.stdin.write("".join(line + "\n" for line in lines))
            p.stdin.flush()
        except BrokenPipeError as exc:
            raise VunoError(f"vuno ended: {self.stderr.strip()[-500:]}") from exc
        self.round_trips += 1
        replies = []
        for _ in lines:
            r = p.stdout.readline()
            if not r:
                rc = p.wait()
                self.returncode = rc
                raise VunoError(f"vuno ended (exit {rc}: {EXIT_MEANING.get(rc, '?')}): {self.stderr.strip()[-500:]}")
            r = r.rstrip("\n")
            if not r.startswith("ok"):
                raise VunoError(f"vuno refused {lines[len(replies)]!r}: {r}")
            replies.append(r[3:])
        return replies

    def command(self, line: str) -> str:
        """Send one raw command line (docs/vuno.md) and return its reply after 'ok '."""
        return self._send(line)[0]

    def commands(self, *lines: str) -> list[str]:
        """Several command lines in one round trip; their replies after 'ok ', in order."""
        return self._send(*lines)

    @staticmethod
    def _step(reply: str) -> Step:
        c, d, r, e, x, *mean = reply.split()
        return Step(int(c), float(d), int(r), int(e), None if int(x) < 0 else int(x),
                    float(mean[0]) if mean else None)

    def run_cycles(self, n: int) -> Step:
        """Advance the AVR by n cycles (lockstep mode) and return the state after them."""
        if int(n) <= 0:
            raise VunoError(f"run_cycles needs a positive cycle count, got {n!r}")
        return self._step(self.command(f"run {int(n)}"))

    def step(self, n: int, imu: Optional[Sequence[int]] = None, encoder: Optional[int] = None) -> Step:
        """One physics step in one round trip: set the IMU sample and the encoder count, run n cycles."""
        lines = []
        if imu is not None:
            lines.append(self._imu_line(imu))
        if encoder is not None:
            lines.append(f"enc {int(encoder)}")
        lines.append(f"run {int(n)}")
        return self._step(self._send(*lines)[-1])

    def step_tapped(self, n: int, imu: Sequence[int], encoder: int) -> tuple[Step, tuple[bytes, bytes, int]]:
        """step() and uart_tapped() in one round trip (after uart_tap()): the state after the n cycles and
        the pty's traffic during them."""
        r = self._send(self._imu_line(imu), f"enc {int(encoder)}", f"run {int(n)}", "uart tap")
        return self._step(r[2]), self.tapped(r[3])

    @staticmethod
    def _imu_line(v: Sequence[int]) -> str:
        if len(v) != 7:
            raise VunoError(f"IMU sample needs 7 values (ax ay az temp gx gy gz), got {len(v)}")
        vals = [int(x) for x in v]
        for x in vals:
            if not -32768 <= x <= 32767:
                raise VunoError(f"IMU value {x} does not fit the chip's int16 registers")
        return "imu " + " ".join(map(str, vals))

    def set_imu(self, ax: int, ay: int, az: int, temp: int, gx: int, gy: int, gz: int) -> None:
        """Raw MPU6050 register values (big-endian int16 on the bus): accel, temperature, gyro."""
        self.command(self._imu_line((ax, ay, az, temp, gx, gy, gz)))

    def set_encoder(self, count: int, window_cycles: Optional[int] = None) -> None:
        """Move the encoder to `count` (x4 edges): the quadrature edges are spread evenly over the next
        run_cycles() in lockstep mode, or over window_cycles (default 16000) when given / free-running."""
        self.command(f"enc {int(count)}" + (f" {int(window_cycles)}" if window_cycles else ""))

    def motor_mean(self, on: bool) -> None:
        """From now on each run's (and exchange's) Step carries mean_duty: the pins' signed duty averaged over the run (sampled
        every 12.5 us), for a plant that integrates the run's time with what the motor saw during it."""
        self.command(f"motor mean {'on' if on else 'off'}")

    def motor(self) -> tuple[float, int]:
        """(duty 0..1 of OC1A, DIR level on PB0)."""
        d, r, *_ = self.command("motor").split()
        return float(d), int(r)

    def cycles(self) -> int:
        return int(self.command("cycles"))

    def profile(self) -> dict:
        """Per-region cycle statistics, CPU load of region 1 and the stack high-water mark."""
        return json.loads(self.command("profile"))

    def profile_reset(self) -> None:
        """The region statistics (count, min, max, mean, cpu_load) start again from now (the stack's mark is kept)."""
        self.command("profile reset")

    def peek(self, addr: int, n: int = 1) -> bytes:
        """n bytes of the AVR's data memory from data address addr (RAM at 0x100.., I/O below)."""
        return bytes.fromhex(self.command(f"peek {int(addr)} {int(n)}"))

    def mpu_fault(self, mode: str) -> None:
        """'none', 'absent' (the chip NACKs), 'frozen' (data registers stop updating) or 'stuck' (it holds
        SCL low: no bus operation ends, until the firmware disables its TWI)."""
        if mode not in ("none", "absent", "frozen", "stuck"):
            raise VunoError(f"MPU6050 fault must be none, absent, frozen or stuck, got {mode!r}")
        self.command(f"mpu fault {mode}")

    def mpu_who_am_i(self, value: int) -> None:
        self.command(f"mpu who {int(value)}")

    def mpu_registers(self) -> dict:
        v = [int(x) for x in self.command("mpu regs").split()]
        keys = ("pwr_mgmt_1", "config", "gyro_config", "accel_config", "smplrt_div", "transactions", "bursts")
        return dict(zip(keys, v))

    def twi_stats(self) -> dict:
        """What the TWI bus did (docs/vuno.md "TWI"): transactions, bytes and NACKs since start; bus and held
        cycles in all and for the last finished transaction (START on an idle bus to the end of its STOP);
        the SCL period TWBR and TWPS give now, in CPU cycles."""
        keys = ("transactions", "bytes", "nacks", "bus_cycles", "held_cycles", "last_bus_cycles",
                "last_held_cycles", "last_cycles", "scl_period")
        return dict(zip(keys, (int(x) for x in self.command("twi").split())))

    def uart_status(self) -> dict:
        c, b, tx, rx, drop, overruns = (int(x) for x in self.command("uart").split())
        return {"connected": bool(c), "firmware_baud": b, "to_client": tx, "from_client": rx, "dropped": drop,
                "rx_overruns": overruns}

    def reset(self) -> None:
        self.command("reset")

    def power_cycle(self) -> None:
        """The board as when this process started: RAM, registers and cycle count zeroed, flash and EEPROM as
        loaded, the MPU6050 at power-on, the encoder at 0, profile and serial channel cleared; a run after it
        is the run a fresh VirtualUno gives (a sweep reuses one per worker). Not with flash/EEPROM files."""
        self.command("power-cycle")

    def uart_tap(self, on: bool = True) -> None:
        """Start (or stop) copying the pty's traffic for uart_tapped(); the client keeps the port."""
        self.command("uart tap " + ("on" if on else "off"))

    @staticmethod
    def tapped(reply: str) -> tuple[bytes, bytes, int]:
        """The reply of `uart tap`: (AVR -> client bytes, client -> AVR bytes, bytes dropped so far)."""
        out, inp, dropped = reply.split()
        return (b"" if out == "-" else bytes.fromhex(out)), (b"" if inp == "-" else bytes.fromhex(inp)), int(dropped)

    def uart_tapped(self) -> tuple[bytes, bytes, int]:
        """The pty's traffic since the last call: (from the AVR, to the AVR, dropped so far)."""
        return self.tapped(self.command("uart tap"))

    # -- the simulated-time serial channel (docs/vuno.md) ---------------------------------------
    def serial_on(self) -> None:
        """Make the command channel the UNO's serial port: bytes reach the UART at the cycle they are sent
        and the AVR's output is collected with cycle stamps (deterministic; the pty is no longer used)."""
        self.command("serial on")

    def serial_send(self, data: bytes) -> int:
        """Queue bytes for the AVR's UART RX (delivered from now at the UART's byte rate); returns the cycle."""
        if not data:
            return self.cycles()
        if len(data) > 2000:
            raise VunoError(f"serial_send takes at most 2000 bytes per call, got {len(data)}")
        return int(self.command("serial send " + bytes(data).hex()))

    def serial_recv(self) -> SerialOutput:
        """What the AVR sent since the last call, and the cycle at which each 0x00 (frame end) went out."""
        data, stamps, dropped = self.command("serial recv").split()
        return SerialOutput(b"" if data == "-" else bytes.fromhex(data),
                            () if stamps == "-" else tuple(int(x) for x in stamps.split(",")), int(dropped))

    def exchange(self, n: int, imu: Optional[Sequence[int]] = None, encoder: Optional[int] = None,
                 send: bytes = b"", until_delimiter: bool = False) -> tuple[Step, SerialOutput]:
        """One lockstep step in one command and one reply (vuno `step`, docs/vuno.md): queue `send` for the
        UART at this cycle (serial channel only), set the IMU sample and the encoder count, run n cycles (or
        until the first 0x00 the AVR sends, with until_delimiter), and return the state after it with what
        the AVR sent meanwhile (as serial_recv; empty without the serial channel)."""
        if int(n) <= 0:
            raise VunoError(f"exchange needs a positive cycle count, got {n!r}")
        parts = [f"step {int(n)}"]
        if imu is not None:
            parts.append(self._imu_line(imu))
        if encoder is not None:
            parts.append(f"enc {int(encoder)}")
        if send:
            if len(send) > 2000:
                raise VunoError(f"exchange sends at most 2000 bytes per step, got {len(send)}")
            parts.append("send " + bytes(send).hex())
        if until_delimiter:
            parts.append("delim")
        c, d, r, e, x, data, stamps, dropped, *mean = self.command(" ".join(parts)).split()
        step = Step(int(c), float(d), int(r), int(e), None if int(x) < 0 else int(x), float(mean[0]) if mean else None)
        return step, SerialOutput(b"" if data == "-" else bytes.fromhex(data),
                                  () if stamps == "-" else tuple(int(s) for s in stamps.split(",")), int(dropped))

    def run_until_delimiter(self, n: int) -> Step:
        """Run at most n cycles, stopping after the instruction that sends a 0x00 on the serial channel."""
        if int(n) <= 0:
            raise VunoError(f"run_until_delimiter needs a positive cycle count, got {n!r}")
        return self._step(self.command(f"run {int(n)} delim"))


def symbol_address(elf: os.PathLike | str, name: str) -> int:
    """Data address of a symbol in an AVR ELF (for peek), via avr-nm."""
    nm = shutil.which("avr-nm")
    if not nm:
        raise VunoError("avr-nm not found (Debian package binutils-avr)")
    out = subprocess.run([nm, str(elf)], capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[2] == name:
            return int(parts[0], 16) & 0xFFFF
    raise VunoError(f"symbol {name} not in {elf}")


def _children_cpu_s() -> float:
    t = os.times()
    return t.children_user + t.children_system


def bench(firmware: os.PathLike | str, seconds: float = 5.0) -> dict:
    """Simulated seconds per wall second for `firmware` run free (no pacing) for `seconds` of AVR time,
    and per CPU second of the vuno process (robust to the machine's load)."""
    c0, t0 = _children_cpu_s(), time.perf_counter()
    with VirtualUno(firmware, lockstep=False, max_seconds=seconds) as uno:
        rc = uno.wait(timeout=max(60.0, seconds * 10))
    wall, cpu = time.perf_counter() - t0, _children_cpu_s() - c0
    if rc not in (EXIT_SIM_LIMIT, EXIT_OK):
        raise VunoError(f"benchmark run ended with exit {rc}: {EXIT_MEANING.get(rc, '?')}")
    return {"simulated_s": seconds, "wall_s": wall, "ratio": seconds / wall, "cpu_s": cpu,
            "cpu_ratio": seconds / cpu if cpu > 0 else float("inf")}


def bench_lockstep(firmware: os.PathLike | str, seconds: float = 2.0, step_cycles: int = 16000) -> dict:
    """The same in lockstep, one command round trip per step of step_cycles (the HIL simulator's use)."""
    steps = int(seconds * F_CPU / step_cycles)
    c0 = _children_cpu_s() + time.process_time()
    with VirtualUno(firmware) as uno:
        t0 = time.perf_counter()
        for k in range(steps):
            uno.step(step_cycles, imu=(0, 0, 16384, 0, k % 100, 0, 0), encoder=k % 50)
        wall = time.perf_counter() - t0
    cpu = _children_cpu_s() + time.process_time() - c0   # the vuno's and this process's (start-up included)
    sim = steps * step_cycles / F_CPU
    return {"simulated_s": sim, "wall_s": wall, "ratio": sim / wall, "steps": steps, "cpu_s": cpu,
            "cpu_ratio": sim / cpu if cpu > 0 else float("inf")}
