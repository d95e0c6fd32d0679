# `framework = arduino` for the offline atmelavr platform (written for this project, see docs/build.md).
#
# Builds the Arduino AVR core that Debian packages (arduino-core-avr) into a static library, puts its
# headers and the board's variant on the include path, and adds its bundled libraries (Wire, SPI, EEPROM,
# SoftwareSerial, ...) to the folders PlatformIO's library finder searches, so `#include <Wire.h>` works
# as it does with PlatformIO's own framework package.
import os
import re
import subprocess
import sys

from SCons.Script import DefaultEnvironment  # pylint: disable=import-error

env = DefaultEnvironment()
board = env.BoardConfig()

# Where Debian puts the core; PIO_OFFLINE_ARDUINO_AVR_DIR points elsewhere (another distribution's layout).
FRAMEWORK_DIR = os.environ.get(
    "PIO_OFFLINE_ARDUINO_AVR_DIR", "/usr/share/arduino/hardware/arduino/avr"
)
core = board.get("build.core", "arduino")
variant = board.get("build.variant", "standard")
CORE_DIR = os.path.join(FRAMEWORK_DIR, "cores", core)
VARIANT_DIR = os.path.join(FRAMEWORK_DIR, "variants", variant)

for path in (CORE_DIR, VARIANT_DIR):
    if not os.path.isdir(path):
        sys.stderr.write(
            "Error: the Arduino AVR core is missing (%s not found); install Debian's "
            "arduino-core-avr (scripts/setup.sh does) or set PIO_OFFLINE_ARDUINO_AVR_DIR\n" % path
        )
        env.Exit(1)


def _core_version():
    # ARDUINO=<major><minor:02><patch:02> as the Arduino IDE defines it, taken from the core's own
    # platform.txt ("version=1.8.7" -> 10807); libraries only ever compare it against 100 or 10x0x.
    try:
        with open(os.path.join(FRAMEWORK_DIR, "platform.txt"), encoding="utf8") as fp:
            m = re.search(r"^version=(\d+)\.(\d+)\.(\d+)", fp.read(), re.M)
        if m:
            return int(m.group(1)) * 10000 + int(m.group(2)) * 100 + int(m.group(3))
    except OSError:
        pass
    return 10807


def _gcc_major():
    try:
        out = subprocess.run(
            [env.subst("$CC"), "-dumpversion"], capture_output=True, text=True, check=True
        ).stdout
        return int(out.strip().split(".")[0])
    except (OSError, ValueError, subprocess.CalledProcessError):
        return 0


env.Append(
    CPPDEFINES=[
        ("ARDUINO", _core_version()),
        "ARDUINO_ARCH_AVR",
    ],
    # As the Arduino IDE compiles sketches: legacy sketches rely on -fpermissive.
    CXXFLAGS=["-fpermissive"],
    CPPPATH=[CORE_DIR, VARIANT_DIR],
    LIBSOURCE_DIRS=[os.path.join(FRAMEWORK_DIR, "libraries")],
)

# gcc-avr 5.4's <float.h> leaves DECIMAL_DIG undefined in C++11 mode, and the core's WString.cpp needs
# it (to size the buffer of String(double)); the compiler's own __DECIMAL_DIG__ is the same value.
if 0 < _gcc_major() < 7:
    env.Append(CPPDEFINES=[("DECIMAL_DIG", "__DECIMAL_DIG__")])

libs = []
if os.listdir(VARIANT_DIR) and any(
    f.endswith((".c", ".cpp", ".S")) for f in os.listdir(VARIANT_DIR)
):
    libs.append(env.BuildLibrary(os.path.join("$BUILD_DIR", "FrameworkArduinoVariant"), VARIANT_DIR))
libs.append(env.BuildLibrary(os.path.join("$BUILD_DIR", "FrameworkArduino"), CORE_DIR))
env.Prepend(LIBS=libs)
