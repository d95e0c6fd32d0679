"""Build the firmware with PlatformIO, offline, through the project's local core directory.

The project's platformio.ini is a standard one (platform atmelavr, board uno, framework arduino). Online,
PlatformIO fetches its registry platform; here (CI, machines without PlatformIO's registry) the same file
builds through `.pio-core`, which `scripts/pio_offline/prepare.py` fills with a local `atmelavr` platform
(Debian's gcc-avr and Arduino core) and PyPI's SCons. `pio_env()` gives the environment for that; `build()`
runs `pio run`, and returns the ELF/HEX paths and the flash/RAM use that PlatformIO's size check printed.

    python -m bikectl.build uno          # build, print a summary
    eval "$(python -m bikectl.build --print-env)" && pio run -e uno
"""
from __future__ import annotations

import argparse
import configparser
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Mapping, Optional

from bikectl import children
from bikectl.errors import BikectlError

REPO_ROOT = Path(__file__).resolve().parents[2]
# Written by scripts/pio_offline/prepare.py once the core directory is complete.
STAMP_NAME = ".bikectl-offline.json"
DEFAULT_TIMEOUT_S = 900.0

# PlatformIO's size check: "RAM:   [==   ]  20.9% (used 428 bytes from 2048 bytes)".
_SIZE_RE = re.compile(r"^(RAM|Flash):\s.*\(used (\d+) bytes from (\d+) bytes\)", re.M)
# One line per compiled translation unit in PlatformIO's non-verbose output.
_COMPILING_RE = re.compile(r"^Compiling (\S+)", re.M)
_ERROR_LINE_RE = re.compile(r"(error|Error|\*\*\*|undefined reference|multiple definition|overflowed by)")
# ld's "region `text' overflowed by N bytes": the program does not fit the flash (or RAM for `data')
_OVERFLOW_RE = re.compile(r"region [`'](\w+)' overflowed by (\d+) bytes")
_REGION_NAMES = {"text": "flash", "data": "RAM"}


@dataclass
class BuildResult:
    """What one `pio run -e <env>` produced."""

    env: str
    project_dir: Path
    build_dir: Path
    elf: Optional[Path]
    hex: Optional[Path]
    flash_used: Optional[int]  # bytes: .text + .data (+ .bootloader), as PlatformIO checks it
    flash_max: Optional[int]  # bytes: board's upload.maximum_size (UNO with optiboot: 32,256)
    ram_used: Optional[int]  # bytes: .data + .bss + .noinit (static RAM, without the stack)
    ram_max: Optional[int]  # bytes: board's upload.maximum_ram_size (UNO: 2,048)
    compiled: List[str] = field(default_factory=list)  # objects (re)compiled by this run
    seconds: float = 0.0
    output: str = ""

    def summary(self) -> str:
        parts = ["%s: %s" % (self.env, self.elf or self.build_dir)]
        if self.flash_used is not None:
            parts.append("flash %d / %d B" % (self.flash_used, self.flash_max))
        if self.ram_used is not None:
            parts.append("RAM %d / %d B" % (self.ram_used, self.ram_max))
        parts.append("%d compiled, %.1f s" % (len(self.compiled), self.seconds))
        return ", ".join(parts)


def core_dir() -> Path:
    """The local PlatformIO core directory (default <repo>/.pio-core; $BIKECTL_PIO_CORE_DIR overrides)."""
    return Path(os.environ.get("BIKECTL_PIO_CORE_DIR", str(REPO_ROOT / ".pio-core"))).resolve()


def pio_env(core: Optional[os.PathLike] = None) -> Dict[str, str]:
    """Environment variables that make `pio` use the local core directory and never touch the network.

    Only the variables to add are returned; merge them into os.environ to run `pio`.
    """
    core = Path(core).resolve() if core is not None else core_dir()
    return {
        "PLATFORMIO_CORE_DIR": str(core),
        # No usage reports, no "new version" or core-package update checks (both would go online).
        "PLATFORMIO_SETTING_ENABLE_TELEMETRY": "No",
        "PLATFORMIO_SETTING_CHECK_PLATFORMIO_INTERVAL": "3650",
        "PLATFORMIO_DISABLE_UPGRADE_CHECK": "true",
        "PLATFORMIO_DISABLE_PROGRESSBAR": "true",
    }


def _check_core(core: Path) -> None:
    if not (core / STAMP_NAME).is_file() or not (core / "platforms" / "atmelavr" / ".piopm").is_file():
        raise BikectlError(
            "the offline PlatformIO core directory %s is not prepared; run scripts/setup.sh "
            "(or .venv/bin/python scripts/pio_offline/prepare.py)" % core
        )


def _project_envs(ini: Path) -> List[str]:
    cp = configparser.ConfigParser(interpolation=None, inline_comment_prefixes=(";",))
    try:
        cp.read(ini, encoding="utf8")
    except configparser.Error as exc:
        raise BikectlError("cannot read %s: %s" % (ini, exc)) from exc
    return [s[4:] for s in cp.sections() if s.startswith("env:")]


def _build_dir(project: Path, env: str) -> Path:
    # PlatformIO's default; a project that moves it ([platformio] build_dir) is read back here.
    cp = configparser.ConfigParser(interpolation=None, inline_comment_prefixes=(";",))
    cp.read(project / "platformio.ini", encoding="utf8")
    base = cp.get("platformio", "build_dir", fallback=".pio/build")
    base_path = Path(base) if Path(base).is_absolute() else project / base
    return base_path / env


def _error_excerpt(output: str, limit: int = 25) -> str:
    lines = [ln for ln in output.splitlines() if _ERROR_LINE_RE.search(ln)]
    lines = [ln for ln in lines if not ln.startswith(("=", "Environment"))]
    if not lines:
        lines = output.strip().splitlines()[-limit:]
    return "\n".join(lines[:limit])


def build(
    env: str,
    project_dir: Optional[os.PathLike] = None,
    *,
    jobs: Optional[int] = None,
    verbose: bool = False,
    targets: Optional[List[str]] = None,
    timeout: float = DEFAULT_TIMEOUT_S,
    extra_env: Optional[Mapping[str, str]] = None,
) -> BuildResult:
    """Run `pio run -e <env>` offline in project_dir (default: the repository) and parse what it built.

    Raises BikectlError when the environment does not exist, the core directory is not prepared, the
    build fails (the message carries the compiler's error lines) or it does not finish within timeout.
    """
    project = Path(project_dir).resolve() if project_dir is not None else REPO_ROOT
    ini = project / "platformio.ini"
    if not ini.is_file():
        raise BikectlError("no platformio.ini in %s" % project)
    envs = _project_envs(ini)
    if env not in envs:
        raise BikectlError(
            "unknown PlatformIO environment %r in %s (known: %s)" % (env, ini, ", ".join(envs) or "none")
        )
    core = core_dir()
    _check_core(core)

    cmd = [sys.executable, "-m", "platformio", "run", "-d", str(project), "-e", env]
    if jobs:
        cmd += ["-j", str(int(jobs))]
    if verbose:
        cmd.append("-v")
    for t in targets or []:
        cmd += ["-t", t]
    run_env = dict(os.environ)
    run_env.update(pio_env(core))
    run_env["PLATFORMIO_NO_ANSI"] = "true"  # plain text to parse
    # The system toolchain and this Python's scripts (pio, scons) first.
    run_env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), run_env.get("PATH", "/usr/bin:/bin")])
    if extra_env:
        run_env.update(extra_env)

    t0 = time.monotonic()
    try:
        proc = children.run(   # the build's process group is stopped on a timeout, an error or a signal
            cmd,
            cwd=str(project),
            env=run_env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired as exc:
        raise BikectlError(
            "`pio run -e %s` did not finish within %.0f s (is it waiting for the network? "
            "check PLATFORMIO_CORE_DIR=%s)" % (env, timeout, core)
        ) from exc
    except OSError as exc:
        raise BikectlError("cannot run PlatformIO (%s): %s" % (cmd[0], exc)) from exc
    seconds = time.monotonic() - t0
    output = proc.stdout or ""
    if proc.returncode != 0:
        over = _OVERFLOW_RE.search(output)
        hint = ""
        if over:
            region = _REGION_NAMES.get(over.group(1), over.group(1))
            hint = ("\nthe firmware does not fit: %s bytes over the UNO's %s; shrink the program "
                    "(avr-nm --size-sort -C on the .elf shows the largest symbols)" % (over.group(2), region))
        raise BikectlError(
            "firmware build `pio run -e %s` failed in %s (exit %d):\n%s%s"
            % (env, project, proc.returncode, _error_excerpt(output), hint)
        )

    build_dir = _build_dir(project, env)
    elf = next(iter(sorted(build_dir.glob("*.elf"))), None)
    hexfile = next(iter(sorted(build_dir.glob("*.hex"))), None)
    sizes = {m.group(1): (int(m.group(2)), int(m.group(3))) for m in _SIZE_RE.finditer(output)}
    flash = sizes.get("Flash", (None, None))
    ram = sizes.get("RAM", (None, None))
    return BuildResult(
        env=env,
        project_dir=project,
        build_dir=build_dir,
        elf=elf,
        hex=hexfile,
        flash_used=flash[0],
        flash_max=flash[1],
        ram_used=ram[0],
        ram_max=ram[1],
        compiled=_COMPILING_RE.findall(output),
        seconds=seconds,
        output=output,
    )


def _shell_quote(value: str) -> str:
    return "'" + value.replace("'", "'\\''") + "'"


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bikectl.build", description="Build firmware offline with PlatformIO.")
    ap.add_argument("env", nargs="?", default="uno", help="platformio.ini environment (default: uno)")
    ap.add_argument("-d", "--project-dir", default=None, help="project folder (default: the repository)")
    ap.add_argument("-v", "--verbose", action="store_true", help="print PlatformIO's whole output")
    ap.add_argument("--print-env", action="store_true", help="print `export` lines for running pio by hand")
    args = ap.parse_args(argv)
    if args.print_env:
        for key, value in pio_env().items():
            print("export %s=%s" % (key, _shell_quote(value)))
        return 0
    try:
        result = build(args.env, args.project_dir)
    except BikectlError as exc:
        print("error: %s" % exc, file=sys.stderr)
        return 1
    if args.verbose:
        print(result.output)
    print(result.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
