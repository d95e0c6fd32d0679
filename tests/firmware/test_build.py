"""The offline PlatformIO build: the set-up step, `pio run` through the local core, bikectl.build.

Everything here is real: PlatformIO from the venv, Debian's avr-gcc and Arduino core, PyPI's SCons. The
sketch fixture (tests/firmware/fixtures/sketch) uses Serial and Wire with the same platform, board and
framework lines as the project's platformio.ini; each test builds a copy of it in a temporary folder.
"""
import configparser
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from bikectl import build as bbuild
from bikectl.errors import BikectlError

REPO = Path(__file__).resolve().parents[2]
PREPARE = REPO / "scripts" / "pio_offline" / "prepare.py"
FIXTURE = Path(__file__).resolve().parent / "fixtures" / "sketch"

pytestmark = pytest.mark.skipif(shutil.which("avr-gcc") is None, reason="needs Debian's gcc-avr")


def run_prepare(core_dir, *extra):
    return subprocess.run(
        [sys.executable, str(PREPARE), "--core-dir", str(core_dir), *extra],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout


def tree_mtimes(root):
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in Path(root).rglob("*")}


@pytest.fixture(scope="session", autouse=True)
def prepared_core():
    """The project's set-up step for the repository's core directory (a no-op when already done)."""
    run_prepare(bbuild.core_dir())
    return bbuild.core_dir()


@pytest.fixture(scope="module")
def clean_build(tmp_path_factory):
    project = tmp_path_factory.mktemp("sketch")
    shutil.copytree(FIXTURE, project, dirs_exist_ok=True, ignore=shutil.ignore_patterns(".pio"))
    return bbuild.build("uno", project)


def avr_size_sections(elf):
    out = subprocess.run(["avr-size", "-A", "-d", str(elf)], capture_output=True, text=True, check=True).stdout
    sizes = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sizes[parts[0]] = int(parts[1])
    return sizes


# --- the set-up step ---------------------------------------------------------------------------------


def test_prepare_creates_core_then_is_a_no_op(tmp_path):
    core = tmp_path / "core"
    first = run_prepare(core)
    assert "prepared" in first
    scons_meta = json.loads((core / "packages" / "tool-scons" / ".piopm").read_text())
    assert scons_meta["spec"]["owner"] == "platformio"
    assert scons_meta["name"] == "tool-scons"
    assert scons_meta["version"] == "4.41101.0"  # PyPI SCons 4.11.1, pinned in pyproject.toml
    assert (core / "packages" / "tool-scons" / "scons.py").is_file()
    assert (core / "packages" / "tool-scons" / "SCons" / "Script" / "Main.py").is_file()
    for name in ("atmelavr", "native"):
        meta = json.loads((core / "platforms" / name / ".piopm").read_text())
        assert meta["type"] == "platform" and meta["name"] == name
    state = json.loads((core / "appstate.json").read_text())
    assert state["settings"]["enable_telemetry"] is False

    before = tree_mtimes(core)
    second = run_prepare(core)
    assert "up to date" in second and "installed" not in second
    assert tree_mtimes(core) == before  # the second run touched nothing


def test_prepare_reinstalls_a_damaged_core_and_drops_stale_links(tmp_path):
    core = tmp_path / "core"
    run_prepare(core)
    (core / "platforms" / "atmelavr" / ".piopm").unlink()
    # What a failed `symlink://` override leaves behind: a link file to a folder that is not there.
    stale = core / "packages" / "framework-arduino-avr.pio-link"
    stale.write_text(json.dumps({"cwd": str(tmp_path), "spec": {"name": "x", "uri": "symlink://gone"}}))
    out = run_prepare(core)
    assert "removed stale" in out and not stale.exists()
    assert "installed platform atmelavr" in out
    assert (core / "platforms" / "atmelavr" / ".piopm").is_file()


def test_scons_version_mapping():
    sys.path.insert(0, str(PREPARE.parent))
    try:
        import prepare  # pylint: disable=import-outside-toplevel
    finally:
        sys.path.pop(0)
    assert prepare.scons_pio_version("4.11.1") == "4.41101.0"
    assert prepare.scons_pio_version("4.8.1") == "4.40801.0"


# --- building through the local core -----------------------------------------------------------------


def test_clean_build_produces_elf_and_hex(clean_build):
    r = clean_build
    assert r.elf is not None and r.elf.name == "firmware.elf"
    assert r.elf.read_bytes()[:4] == b"\x7fELF"
    assert r.hex is not None and r.hex.read_text().startswith(":")
    assert r.hex.read_text().rstrip().endswith(":00000001FF")  # Intel HEX end-of-file record
    # The Arduino core was compiled from Debian's package, Wire found by the library finder.
    assert any("FrameworkArduino/WString.cpp.o" in c for c in r.compiled)
    assert any("/Wire/" in c for c in r.compiled)
    assert "Dependency Graph" in r.output and "Wire" in r.output


def test_size_report_is_parsed_and_matches_avr_size(clean_build):
    r = clean_build
    assert (r.flash_max, r.ram_max) == (32256, 2048)  # UNO with optiboot
    s = avr_size_sections(r.elf)
    assert r.flash_used == s.get(".text", 0) + s.get(".data", 0) + s.get(".bootloader", 0)
    assert r.ram_used == s.get(".data", 0) + s.get(".bss", 0) + s.get(".noinit", 0)
    assert 0 < r.flash_used < r.flash_max and 0 < r.ram_used < r.ram_max


def test_rebuild_is_incremental(clean_build):
    project = clean_build.project_dir
    elf_mtime = clean_build.elf.stat().st_mtime_ns
    again = bbuild.build("uno", project)
    assert again.compiled == []
    assert again.elf.stat().st_mtime_ns == elf_mtime
    assert again.flash_used == clean_build.flash_used

    main = project / "src" / "main.cpp"
    main.write_text(main.read_text() + "\n// touched by the incremental test\nint touched_marker;\n")
    third = bbuild.build("uno", project)
    assert third.compiled == [".pio/build/uno/src/main.cpp.o"]  # the core and Wire are not rebuilt


def test_compile_error_is_a_clear_bikectl_error(tmp_path):
    shutil.copytree(FIXTURE, tmp_path / "p", ignore=shutil.ignore_patterns(".pio"))
    (tmp_path / "p" / "src" / "main.cpp").write_text(
        "#include <Arduino.h>\nvoid setup() { int x = undeclared_thing; }\nvoid loop() {}\n"
    )
    with pytest.raises(BikectlError) as exc:
        bbuild.build("uno", tmp_path / "p")
    msg = str(exc.value)
    assert "pio run -e uno" in msg and "failed" in msg
    assert "src/main.cpp:2" in msg and "undeclared_thing" in msg


def test_program_too_big_for_the_flash_says_so_and_by_how_much(tmp_path):
    shutil.copytree(FIXTURE, tmp_path / "p", ignore=shutil.ignore_patterns(".pio"))
    # 2 x 17,000 bytes of flash data (an AVR array stays under 32 KB): more than the 32,256 B the UNO
    # leaves beside optiboot
    (tmp_path / "p" / "src" / "main.cpp").write_text(
        "#include <Arduino.h>\n#include <avr/pgmspace.h>\n"
        "const uint8_t a[17000] PROGMEM = {1};\nconst uint8_t b[17000] PROGMEM = {2};\n"
        "void setup() { Serial.begin(9600); }\n"
        "void loop() { unsigned i = millis() % 17000; Serial.write(pgm_read_byte(&a[i]) + pgm_read_byte(&b[i])); }\n")
    with pytest.raises(BikectlError, match=r"does not fit: \d+ bytes over the UNO's flash"):
        bbuild.build("uno", tmp_path / "p")


def test_unknown_env_and_missing_project_are_errors(tmp_path):
    with pytest.raises(BikectlError, match=r"unknown PlatformIO environment 'nope'.*known: uno, native"):
        bbuild.build("nope", FIXTURE)
    with pytest.raises(BikectlError, match="no platformio.ini"):
        bbuild.build("uno", tmp_path)


def test_unprepared_core_is_an_error(tmp_path, monkeypatch):
    monkeypatch.setenv("BIKECTL_PIO_CORE_DIR", str(tmp_path / "empty"))
    with pytest.raises(BikectlError, match="not prepared; run scripts/setup.sh"):
        bbuild.build("uno", FIXTURE)


def test_native_platform_builds_and_runs_a_host_program(tmp_path):
    shutil.copytree(FIXTURE, tmp_path / "p", ignore=shutil.ignore_patterns(".pio"))
    r = bbuild.build("native", tmp_path / "p", targets=["exec"])
    assert "native ok" in r.output
    assert r.flash_used is None and r.hex is None


def test_build_works_without_any_network(tmp_path):
    """The whole `pio run` in a network namespace with no interfaces: nothing can be fetched."""
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-rn", "true"]).returncode != 0:
        pytest.skip("unshare -rn (a private network namespace) is not permitted here")
    shutil.copytree(FIXTURE, tmp_path / "p", ignore=shutil.ignore_patterns(".pio"))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "host"), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run(
        ["unshare", "-rn", sys.executable, "-m", "bikectl.build", "uno", "-d", str(tmp_path / "p")],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert "flash" in proc.stdout and "/ 32256 B" in proc.stdout
    assert (tmp_path / "p" / ".pio" / "build" / "uno" / "firmware.hex").is_file()


def test_pio_env_names_the_core_and_turns_off_the_network():
    env = bbuild.pio_env()
    assert env["PLATFORMIO_CORE_DIR"] == str(bbuild.core_dir())
    assert env["PLATFORMIO_SETTING_ENABLE_TELEMETRY"] == "No"
    assert env["PLATFORMIO_DISABLE_UPGRADE_CHECK"] == "true"


# --- the project's own platformio.ini ----------------------------------------------------------------


def test_project_ini_is_the_standard_one():
    cp = configparser.ConfigParser(interpolation=None, inline_comment_prefixes=(";",))
    cp.read(REPO / "platformio.ini")
    uno = cp["env:uno"]
    assert (uno["platform"], uno["board"], uno["framework"]) == ("atmelavr", "uno", "arduino")
    assert cp["platformio"]["src_dir"] == "firmware/src"
    assert cp["env:uno_hil"]["extends"] == "env:uno"
    assert "-DBIKE_HIL=1" in cp["env:uno_hil"]["build_flags"]


@pytest.mark.skipif(not (REPO / "firmware" / "src").is_dir() or not any((REPO / "firmware" / "src").glob("*.cpp")),
                    reason="firmware/src not written yet")
@pytest.mark.parametrize("env_name", ["uno", "uno_hil"])
def test_project_firmware_builds_from_repo_root_with_pio_env(env_name, tmp_path):
    """The docs' one-liner: plain `pio run -e <env>` started in the repository with pio_env()."""
    env = dict(os.environ, **bbuild.pio_env())
    env["PLATFORMIO_BUILD_DIR"] = str(tmp_path)  # keep the developer's .pio untouched
    pio = [sys.executable, "-m", "platformio"]
    proc = subprocess.run([*pio, "run", "-e", env_name], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=900, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert (tmp_path / env_name / "firmware.elf").is_file()
    assert "Flash:" in proc.stdout and "from 32256 bytes" in proc.stdout


def test_project_ini_mechanism_on_stand_in_sources(tmp_path):
    """The repository's platformio.ini, unchanged, on a stand-in firmware tree: firmware/src is the
    Arduino entry point, firmware/core/*.cpp are compiled in and on the include path, and uno_hil adds
    BIKE_HIL=1 (checked by the preprocessor)."""
    shutil.copy(REPO / "platformio.ini", tmp_path / "platformio.ini")
    (tmp_path / "firmware" / "src").mkdir(parents=True)
    (tmp_path / "firmware" / "core").mkdir(parents=True)
    (tmp_path / "firmware" / "core" / "stand_in.h").write_text("int stand_in_twice(int x);\n")
    (tmp_path / "firmware" / "core" / "stand_in.cpp").write_text(
        '#include "stand_in.h"\nint stand_in_twice(int x) { return 2 * x; }\n'
    )
    (tmp_path / "firmware" / "src" / "main.cpp").write_text(
        "#include <Arduino.h>\n#include <Wire.h>\n#include \"stand_in.h\"\n"
        "#ifndef BIKE_HIL\n#define BIKE_HIL 0\n#endif\n"
        "void setup() { Serial.begin(250000); Wire.begin(); Serial.println(stand_in_twice(BIKE_HIL)); }\n"
        "void loop() {}\n"
    )
    uno = bbuild.build("uno", tmp_path)
    assert any(c.endswith("core/stand_in.cpp.o") for c in uno.compiled)
    assert uno.elf == tmp_path / ".pio" / "build" / "uno" / "firmware.elf"
    hil = bbuild.build("uno_hil", tmp_path, verbose=True)
    assert "-DBIKE_HIL=1" in hil.output
    assert hil.hex is not None and hil.hex.is_file()
