# Build script of the offline `atmelavr` platform (written for this project, see docs/build.md).
#
# PlatformIO's own builder (platformio/builder/main.py) sets up the project, the library finder and the
# size check, then runs this script, which only has to name the toolchain, give the MCU-wide flags and
# declare the ELF -> HEX -> upload targets. The toolchain is the system's (Debian's gcc-avr, binutils-avr,
# avr-libc, avrdude) found on PATH: this platform has no packages, so PlatformIO never has to fetch one.
import os
import shutil
import sys

from SCons.Script import (  # pylint: disable=import-error
    COMMAND_LINE_TARGETS,
    AlwaysBuild,
    Builder,
    Default,
    DefaultEnvironment,
)

env = DefaultEnvironment()

if "BOARD" not in env:
    sys.stderr.write("Error: the offline atmelavr platform needs `board = ...` in platformio.ini\n")
    env.Exit(1)

for tool in ("avr-gcc", "avr-g++", "avr-gcc-ar", "avr-objcopy", "avr-size"):
    if not shutil.which(tool, path=env["ENV"].get("PATH", os.environ.get("PATH"))):
        sys.stderr.write(
            "Error: `%s` is not on PATH; install Debian's gcc-avr, binutils-avr and avr-libc "
            "(scripts/setup.sh does)\n" % tool
        )
        env.Exit(1)

# PlatformIO's own platforms call the program "firmware" (.pio/build/<env>/firmware.elf); so does this one.
if env.get("PROGNAME", "program") == "program":
    env.Replace(PROGNAME="firmware")

env.Replace(
    # The gcc-ar/gcc-ranlib wrappers load the LTO plugin, so archives of -flto objects keep an index.
    AR="avr-gcc-ar",
    AS="avr-gcc",
    CC="avr-gcc",
    CXX="avr-g++",
    GDB="avr-gdb",
    OBJCOPY="avr-objcopy",
    RANLIB="avr-gcc-ranlib",
    SIZETOOL="avr-size",
    ARFLAGS=["rc"],
    PROGSUFFIX=".elf",
    # What the UNO's limits are checked against: flash = code + initialised data (+ a bootloader
    # section if any), RAM = initialised + zeroed + no-init data. `avr-size -A` prints one line per section.
    SIZECHECKCMD="$SIZETOOL -A -d $SOURCES",
    SIZEPROGREGEXP=r"^(?:\.text|\.data|\.bootloader)\s+(\d+).*",
    SIZEDATAREGEXP=r"^(?:\.data|\.bss|\.noinit)\s+(\d+).*",
    SIZEEEPROMREGEXP=r"^(?:\.eeprom)\s+(\d+).*",
    SIZEPRINTCMD="$SIZETOOL -B -d $SOURCES",
    UPLOADER="avrdude",
    UPLOADERFLAGS=[
        "-p", "$BOARD_MCU",
        "-C", os.environ.get("PIO_OFFLINE_AVRDUDE_CONF", "/etc/avrdude.conf"),
        "-c", "$UPLOAD_PROTOCOL",
        "-b", "$UPLOAD_SPEED",
        "-D",
    ],
    UPLOADCMD="$UPLOADER $UPLOADERFLAGS -P $UPLOAD_PORT -U flash:w:$SOURCES:i",
)

env.Append(
    ASFLAGS=["-x", "assembler-with-cpp", "-flto", "-mmcu=$BOARD_MCU"],
    CCFLAGS=[
        "-Os",
        "-Wall",
        "-ffunction-sections",
        "-fdata-sections",
        "-flto",
        "-mmcu=$BOARD_MCU",
    ],
    CFLAGS=["-std=gnu11", "-fno-fat-lto-objects"],
    # gnu++11: the project's code must build with Debian's gcc-avr 5.4 and with newer toolchains.
    CXXFLAGS=["-std=gnu++11", "-fno-exceptions", "-fno-threadsafe-statics"],
    CPPDEFINES=[("F_CPU", "$BOARD_F_CPU")],
    LINKFLAGS=[
        "-Os",
        "-mmcu=$BOARD_MCU",
        "-Wl,--gc-sections",
        "-flto",
        "-fuse-linker-plugin",
    ],
    LIBS=["m"],
    BUILDERS=dict(
        ElfToHex=Builder(
            action=env.VerboseAction(
                "$OBJCOPY -O ihex -R .eeprom $SOURCES $TARGET", "Building $TARGET"
            ),
            suffix=".hex",
        ),
        ElfToEep=Builder(
            action=env.VerboseAction(
                "$OBJCOPY -O ihex -j .eeprom --set-section-flags=.eeprom=alloc,load "
                "--no-change-warnings --change-section-lma .eeprom=0 $SOURCES $TARGET",
                "Building $TARGET",
            ),
            suffix=".eep",
        ),
    ),
)

if "nobuild" in COMMAND_LINE_TARGETS:
    target_elf = os.path.join("$BUILD_DIR", "${PROGNAME}.elf")
    target_hex = os.path.join("$BUILD_DIR", "${PROGNAME}.hex")
else:
    target_elf = env.BuildProgram()
    target_hex = env.ElfToHex(os.path.join("$BUILD_DIR", "${PROGNAME}"), target_elf)
    env.Depends(target_hex, env.ElfToEep(os.path.join("$BUILD_DIR", "${PROGNAME}"), target_elf))

AlwaysBuild(env.Alias("nobuild", target_hex))
target_buildprog = env.Alias("buildprog", target_hex, target_hex)

target_size = env.Alias(
    "size", target_elf, env.VerboseAction("$SIZEPRINTCMD", "Calculating size $SOURCE")
)
AlwaysBuild(target_size)

env.AddPlatformTarget(
    "upload",
    target_hex,
    [
        env.VerboseAction(env.AutodetectUploadPort, "Looking for upload port..."),
        env.VerboseAction("$UPLOADCMD", "Uploading $SOURCE"),
    ],
    "Upload",
)

Default([target_buildprog, target_size])
