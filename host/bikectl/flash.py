"""Put a firmware on the UNO: build it with PlatformIO (bikectl.build), upload it with avrdude through the
board's bootloader (optiboot, STK500v1 at 115200 baud), verify it, and check that it answers.

    from bikectl.flash import upload_hex, build_and_upload
    r = upload_hex("firmware.hex", "/dev/ttyACM0", progress=lambda phase, frac: ...)
    r.bytes_written, r.bytes_verified, r.seconds
    f = build_and_upload("uno", port=None)     # port None: the single likely UNO; f.build, f.upload, f.version

avrdude is run directly, for a given HEX and after a build alike (rather than PlatformIO's `upload` target):
one upload path whose progress and errors this module reads, with the port chosen by bikectl.ports, and
no network access (PlatformIO would fetch its own tool-avrdude package). Every avrdude failure is turned
into what to do about it (no sync, port busy, permission, verify mismatch, wrong chip); the raw avrdude
output stays on the exception (`.output`) and `bikectl flash -v` prints it."""
from __future__ import annotations

import os
import re
import select
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from . import children
from .errors import BikectlError

UPLOAD_BAUD = 115200          # optiboot on the UNO (an old UNO's ATmegaBOOT or a Nano's old bootloader: 57600)
APP_FLASH_MAX = 32256         # 32 KB minus optiboot's 512 bytes
UPLOAD_TIMEOUT_S = 180.0
DEFAULT_ATTEMPTS = 3          # avrdude's sync attempts (each waits about 6 s without an answer; its default is 10)

Progress = Callable[[str, float], None]   # (phase: "reading" | "writing" | "verifying", fraction 0..1)


class FlashError(BikectlError):
    """An upload failed; `output` has avrdude's own text."""

    def __init__(self, text: str, output: str = ""):
        super().__init__(text)
        self.output = output


@dataclass
class HexInfo:
    path: Path
    data_bytes: int       # bytes in data records
    end_address: int      # one past the highest byte


@dataclass
class UploadResult:
    port: str
    hex: Path
    bytes_written: int
    bytes_verified: int       # 0 with verify=False
    seconds: float
    output: str = field(repr=False, default="")


def read_hex(path: os.PathLike) -> HexInfo:
    """Check an Intel HEX file (records, checksums, end record) and that it fits beside optiboot."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise FlashError(f"HEX file {path} not found (build it: bikectl flash without --hex, or "
                         "python -m bikectl.build uno)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise FlashError(f"cannot read HEX file {path}: {e}") from None
    data, end, base, seen_eof = 0, 0, 0, False
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        try:
            if not line.startswith(":"):
                raise ValueError
            rec = bytes.fromhex(line[1:])
        except ValueError:
            raise FlashError(f"{path} is not an Intel HEX file (line {n} does not start with ':' and hex digits); "
                             "give the .hex PlatformIO builds, not the .elf or .bin") from None
        if len(rec) < 5 or len(rec) != rec[0] + 5:
            raise FlashError(f"{path}: line {n} has the wrong length (truncated file?)")
        if sum(rec) & 0xFF:
            raise FlashError(f"{path}: line {n} has a bad checksum (corrupted file?)")
        count, addr, kind = rec[0], (rec[1] << 8) | rec[2], rec[3]
        if kind == 0:
            data += count
            end = max(end, base + addr + count)
        elif kind == 1:
            seen_eof = True
            break
        elif kind == 2:
            base = int.from_bytes(rec[4:6], "big") << 4
        elif kind == 4:
            base = int.from_bytes(rec[4:6], "big") << 16
    if not seen_eof:
        raise FlashError(f"{path}: no end-of-file record (truncated file?)")
    if data == 0:
        raise FlashError(f"{path} holds no data")
    if end > APP_FLASH_MAX:
        raise FlashError(f"{path} ends at byte {end}: beyond the {APP_FLASH_MAX} bytes of an UNO's flash "
                         "left by optiboot (a firmware with a bootloader merged in, or too large)")
    return HexInfo(path, data, end)


def find_avrdude(avrdude: Optional[str] = None) -> str:
    exe = shutil.which(avrdude or os.environ.get("BIKECTL_AVRDUDE", "avrdude"))
    if not exe:
        raise FlashError(f"avrdude not found ({avrdude or 'avrdude'} is not on PATH): install it "
                         "(sudo apt-get install avrdude) or pass --avrdude PATH")
    return exe


# avrdude's words -> what to do (checked in order; the first match explains the failure)
_DIAGNOSES = [
    (re.compile(r"can't open device .*(Device or resource busy|Resource temporarily unavailable)"),
     "port {port} is busy: another program has it open (a serial monitor, the Arduino IDE, bikectl monitor); "
     "close it and try again"),
    (re.compile(r"can't open device .*Permission denied"),
     "permission denied opening {port}: add your user to the dialout group (sudo usermod -aG dialout $USER, "
     "then log out and in again)"),
    (re.compile(r"can't open device .*No such file or directory"),
     "no such port {port}: is the board plugged in? (`bikectl ports` lists the serial ports)"),
    (re.compile(r"verification (error|mismatch)|verify error", re.I),
     "the flash read back differs from {hex} (verify failed): try again; if it keeps failing, the board's "
     "flash or power is bad"),
    (re.compile(r"[Ee]xpected signature for (\S+)"),
     "the chip on {port} is not an ATmega328P (its signature differs): is this an UNO? (-F is not offered: "
     "a wrong chip would be bricked)"),
    (re.compile(r"not in sync|programmer is not responding|unable to open programmer", re.I),
     "no sync with the bootloader on {port}: wrong port (`bikectl ports`), the board did not reset into its "
     "bootloader (press its reset button just as the upload starts), or the board has another bootloader "
     "(an old UNO or a Nano with the old bootloader: --upload-baud 57600)"),
]


def diagnose(output: str, port: str, hex_path) -> str:
    for pattern, text in _DIAGNOSES:
        if pattern.search(output):
            return text.format(port=port, hex=hex_path)
    tail = "\n".join(ln for ln in output.strip().splitlines()[-6:])
    return f"avrdude failed on {port}:\n{tail}"


class _ProgressParser:
    """avrdude without a terminal prints 'Writing | ' then one '#' per 2 %, then ' | 100% 1.23s'."""

    def __init__(self, progress: Optional[Progress]):
        self.progress = progress
        self.text = ""
        self.phase = None
        self.hashes = 0
        self.wrote = False

    def feed(self, chunk: str) -> None:
        for ch in chunk:
            self.text += ch
            if self.phase is not None:
                if ch == "#":
                    self.hashes += 1
                    self._report(min(self.hashes / 50.0, 1.0))
                elif ch == "\n":
                    if self.hashes < 50:
                        self._report(1.0)
                    self.phase = None
                continue
            tail = self.text[-10:]
            for word, phase in (("Writing | ", "writing"), ("Reading | ", "reading")):
                if tail.endswith(word):
                    if phase == "writing":
                        self.wrote = True
                    elif self.wrote:
                        phase = "verifying"
                    self.phase, self.hashes = phase, 0
                    self._report(0.0)

    def _report(self, frac: float) -> None:
        if self.progress and self.phase:
            self.progress(self.phase, frac)


def _hold_port(port: str):
    """Open the port with bikectl's exclusive lock for the upload's duration: a busy port is named before
    avrdude starts, and no other bikectl command can take it in the middle of an upload. The open resets
    the board through DTR (bikectl.autoreset), so optiboot is waiting when avrdude starts (avrdude also
    pulses DTR itself, which a pty such as the virtual UNO's cannot carry)."""
    from .connection import open_port
    if "://" in port:
        raise FlashError(f"{port}: avrdude needs a serial device path, not a pyserial URL")
    return open_port(port, UPLOAD_BAUD, reset=True)


def upload_hex(hex_path: os.PathLike, port: str, progress: Optional[Progress] = None, *,
               avrdude: Optional[str] = None, baud: int = UPLOAD_BAUD, verify: bool = True,
               attempts: int = DEFAULT_ATTEMPTS, timeout: float = UPLOAD_TIMEOUT_S) -> UploadResult:
    """Write `hex_path` to the UNO's flash on `port` through its bootloader, and (verify) read it back."""
    info = read_hex(hex_path)
    exe = find_avrdude(avrdude)
    cmd = [exe, "-c", "arduino", "-p", "atmega328p", "-P", port, "-b", str(int(baud)),
           "-D",                        # optiboot cannot chip-erase; it erases each page as it writes
           "-x", f"attempts={max(1, int(attempts))}",
           "-U", f"flash:w:{info.path}:i"]
    if not verify:
        cmd.append("-V")
    held = _hold_port(port)
    parser = _ProgressParser(progress)
    t0 = time.monotonic()
    try:
        try:
            proc = children.popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT)
        except OSError as e:
            raise FlashError(f"cannot run {exe}: {e}") from None
        fd = proc.stdout.fileno()
        try:
            while True:
                left = timeout - (time.monotonic() - t0)
                if left <= 0:
                    proc.kill()
                    proc.wait()
                    raise FlashError(f"avrdude did not finish within {timeout:g} s on {port}", parser.text)
                ready, _, _ = select.select([fd], [], [], min(left, 0.5))
                if ready:
                    chunk = os.read(fd, 4096)
                    if not chunk:
                        break
                    parser.feed(chunk.decode("utf-8", "replace"))
            rc = proc.wait()
        finally:
            children.stop(proc, grace=1.0)   # on an error or a signal: avrdude never outlives us
            proc.stdout.close()
    finally:
        held.close()
    seconds = time.monotonic() - t0
    out = parser.text
    if rc != 0:
        raise FlashError(diagnose(out, port, info.path), out)
    written = _bytes(out, r"(\d+) bytes of flash written")
    verified = _bytes(out, r"(\d+) bytes of flash verified")
    if verify and verified != written:
        raise FlashError(f"avrdude wrote {written} bytes but verified {verified}: "
                         + diagnose(out, port, info.path), out)
    return UploadResult(port, info.path, written, verified, seconds, out)


def _bytes(out: str, pattern: str) -> int:
    m = re.findall(pattern, out)
    return int(m[-1]) if m else 0


# ------------------------------------------------------------------ build + upload
ENVS = ("uno", "uno_hil")


@dataclass
class FlashResult:
    build: Optional[object]     # bikectl.build.BuildResult, None when a HEX was given or --no-build
    upload: UploadResult
    version: Optional[object]   # the VERSION message of the flashed firmware (check=True)


def built_hex(env: str, project_dir: Optional[os.PathLike] = None) -> Path:
    """The HEX a previous build of `env` left (for --no-build)."""
    from .build import REPO_ROOT, _build_dir
    project = Path(project_dir) if project_dir else REPO_ROOT
    p = _build_dir(project, env) / "firmware.hex"
    if not p.is_file():
        raise FlashError(f"no built firmware for {env} at {p}: build it (drop --no-build)")
    return p


def build_and_upload(env: str = "uno", port: Optional[str] = None, progress: Optional[Progress] = None, *,
                     hex_path: Optional[os.PathLike] = None, build: bool = True,
                     project_dir: Optional[os.PathLike] = None, check: bool = True, **upload_options) -> FlashResult:
    """Build `env` (unless hex_path is given or build=False), upload it to `port` (None: the single likely
    UNO), then (check) shake hands with the new firmware: it must answer with this checkout's schema."""
    from .ports import pick_port
    if env not in ENVS:
        raise FlashError(f"unknown firmware environment {env!r}: one of {', '.join(ENVS)}")
    if hex_path is not None:
        read_hex(hex_path)          # a bad file is named before the port is looked for
    device = pick_port(port)
    built = None
    if hex_path is None:
        if build:
            from .build import build as pio_build
            if progress:
                progress("building", 0.0)
            built = pio_build(env, project_dir)
            if built.hex is None:
                raise FlashError(f"the {env} build produced no HEX in {built.build_dir}")
            hex_path = built.hex
            if progress:
                progress("building", 1.0)
        else:
            hex_path = built_hex(env, project_dir)
    up = upload_hex(hex_path, device, progress, **upload_options)
    version = None
    if check:
        from .connection import connect
        try:
            with connect(device) as link:
                version = link.version
        except BikectlError as e:
            raise FlashError(f"{up.bytes_written} bytes flashed and verified, but the new firmware does not "
                             f"answer: {e}") from None
    return FlashResult(built, up, version)
