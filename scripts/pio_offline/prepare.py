#!/usr/bin/env python3
"""Prepare the local PlatformIO core directory that builds this project without PlatformIO's registry.

Run with the project's virtual environment (it needs the installed `platformio` and `scons`):

    .venv/bin/python scripts/pio_offline/prepare.py [--core-dir DIR] [--force]

It lays out, in DIR (default: <repo>/.pio-core, or $BIKECTL_PIO_CORE_DIR):
  platforms/atmelavr/   our platform (scripts/pio_offline/platforms/atmelavr): Debian's gcc-avr + Arduino core
  platforms/native/     our platform for host builds with gcc
  packages/tool-scons/  PyPI's SCons (from the venv) laid out as PlatformIO's core package `tool-scons`
  appstate.json         PlatformIO's state: this version already "seen", telemetry off, no update checks

A package is only recognised by PlatformIO when it carries a `.piopm` metadata file; `tool-scons` must name
owner `platformio` and a version matching the core's requirement (SCons X.Y.Z is X.(X*10000+Y*100+Z).0),
or `pio run` tries to download it. The step is idempotent: a stamp holds a hash of everything it installs
from, and a second run with nothing changed only compares the stamp (well under a second).
"""
import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
PLATFORMS = ("atmelavr", "native")
STAMP = ".bikectl-offline.json"
# Bump when the layout produced here changes in a way the hashed inputs do not show.
LAYOUT_VERSION = 1


class PrepareError(Exception):
    pass


def log(msg):
    print("pio-offline: %s" % msg, flush=True)


def scons_pio_version(scons_version):
    """PlatformIO's version for SCons X.Y.Z: X.(X*10000 + Y*100 + Z).0 (4.11.1 -> 4.41101.0)."""
    parts = [int(p) for p in scons_version.split(".")[:3]]
    while len(parts) < 3:
        parts.append(0)
    major, minor, patch = parts
    return "%d.%d.0" % (major, major * 10000 + minor * 100 + patch)


def check_scons_requirement(pio_version):
    # The core refuses (and tries to download) a tool-scons outside its requirement: say so here instead.
    from platformio.dependencies import get_core_dependencies  # pylint: disable=import-outside-toplevel
    import semantic_version  # pylint: disable=import-outside-toplevel

    requirement = get_core_dependencies()["tool-scons"]
    if semantic_version.Version(pio_version) not in semantic_version.SimpleSpec(requirement):
        raise PrepareError(
            "the installed SCons maps to tool-scons %s, but this PlatformIO needs %s; "
            "install the matching SCons into .venv (pyproject.toml pins it)" % (pio_version, requirement)
        )
    return requirement


def inputs_digest(extra):
    h = hashlib.sha256()
    h.update(json.dumps(extra, sort_keys=True).encode())
    for name in PLATFORMS + ("prepare.py",):
        root = HERE / "platforms" / name if name != "prepare.py" else HERE / name
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for path in files:
            if "__pycache__" in path.parts:
                continue
            h.update(str(path.relative_to(HERE)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def write_piopm(pkg_dir, pkg_type, name, version, owner=None, requirements=None):
    meta = {
        "type": pkg_type,
        "name": name,
        "version": version,
        "spec": {
            "owner": owner,
            "id": None,
            "name": name,
            "requirements": requirements,
            "uri": None,
        },
    }
    (pkg_dir / ".piopm").write_text(json.dumps(meta) + "\n", encoding="utf8")


def remove_stale_links(core_dir):
    # A failed `symlink://` override leaves <name>.pio-link behind, and every later run of the core
    # trips over it; none belongs in this core directory, so drop any that point nowhere.
    for sub in ("platforms", "packages"):
        d = core_dir / sub
        if not d.is_dir():
            continue
        for link in d.glob("*.pio-link"):
            try:
                data = json.loads(link.read_text(encoding="utf8"))
                uri = data["spec"]["uri"]
                target = Path(data.get("cwd", "."), uri[len("symlink://"):])
                ok = target.is_dir()
            except (OSError, ValueError, KeyError, TypeError):
                ok = False
            if not ok:
                link.unlink()
                log("removed stale %s" % link)


def replace_dir(tmp, dest):
    # Build beside the destination, then swap, so an interrupted run never leaves half a package.
    old = dest.with_name(dest.name + ".old")
    if old.exists():
        shutil.rmtree(old)
    if dest.exists() or dest.is_symlink():
        if dest.is_symlink() or dest.is_file():
            dest.unlink()
        else:
            dest.rename(old)
    tmp.rename(dest)
    if old.exists():
        shutil.rmtree(old)


def install_platform(core_dir, name):
    src = HERE / "platforms" / name
    dest = core_dir / "platforms" / name
    tmp = dest.with_name(dest.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    manifest = json.loads((src / "platform.json").read_text(encoding="utf8"))
    write_piopm(tmp, "platform", manifest["name"], manifest["version"], owner="platformio")
    replace_dir(tmp, dest)
    log("installed platform %s %s" % (name, manifest["version"]))


SCONS_LAUNCHER = '''\
# Entry point PlatformIO runs as `python <tool-scons>/scons.py ...` (written by scripts/pio_offline/prepare.py).
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from SCons.Script.Main import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
'''


def install_scons(core_dir, scons_version, pio_version, requirement):
    import SCons  # pylint: disable=import-outside-toplevel

    src = Path(SCons.__file__).resolve().parent
    dest = core_dir / "packages" / "tool-scons"
    tmp = dest.with_name(dest.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    shutil.copytree(src, tmp / "SCons", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (tmp / "scons.py").write_text(SCONS_LAUNCHER, encoding="utf8")
    manifest = {
        "name": "tool-scons",
        "version": pio_version,
        "description": "SCons %s from PyPI, laid out for PlatformIO" % scons_version,
        "keywords": ["build tools"],
        "license": "MIT",
    }
    (tmp / "package.json").write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf8")
    write_piopm(tmp, "tool", "tool-scons", pio_version, owner="platformio", requirements=requirement)
    replace_dir(tmp, dest)
    log("installed tool-scons %s (SCons %s)" % (pio_version, scons_version))


def write_appstate(core_dir, pio_core_version):
    # PlatformIO's own state file. `last_version` equal to the running core means no "upgrade" step
    # (which would update core packages over the network); the checks' timestamps and the settings
    # keep it from looking for updates or sending telemetry even if the environment is not set.
    path = core_dir / "appstate.json"
    try:
        state = json.loads(path.read_text(encoding="utf8"))
        if not isinstance(state, dict):
            state = {}
    except (OSError, ValueError):
        state = {}
    now = int(time.time())
    state["last_version"] = pio_core_version
    state.setdefault("created_at", now)
    checks = state.setdefault("last_check", {})
    checks["platformio_upgrade"] = now
    checks["prune_system"] = now
    settings = state.setdefault("settings", {})
    settings["enable_telemetry"] = False
    settings["check_platformio_interval"] = 3650
    path.write_text(json.dumps(state, indent=2) + "\n", encoding="utf8")
    log("wrote %s" % path)


def prepare(core_dir, force=False):
    t0 = time.monotonic()
    core_dir = Path(core_dir).resolve()
    try:
        scons_version = metadata.version("scons")
        pio_core_version = metadata.version("platformio")
    except metadata.PackageNotFoundError as exc:
        raise PrepareError(
            "%s is not installed in this Python (%s); run scripts/setup.sh, or run this script with "
            ".venv/bin/python" % (exc.name, sys.executable)
        ) from exc
    pio_version = scons_pio_version(scons_version)
    extra = {
        "layout": LAYOUT_VERSION,
        "scons": scons_version,
        "platformio": pio_core_version,
        "python": sys.executable,
    }
    digest = inputs_digest(extra)
    stamp = core_dir / STAMP
    expected = [core_dir / "platforms" / n / ".piopm" for n in PLATFORMS]
    expected.append(core_dir / "packages" / "tool-scons" / ".piopm")
    if core_dir.is_dir():
        remove_stale_links(core_dir)
    try:
        current = json.loads(stamp.read_text(encoding="utf8")).get("digest")
    except (OSError, ValueError, AttributeError):
        current = None
    if not force and current == digest and all(p.is_file() for p in expected):
        log("up to date (%s, %.2f s)" % (core_dir, time.monotonic() - t0))
        return False

    requirement = check_scons_requirement(pio_version)
    for sub in ("platforms", "packages"):
        (core_dir / sub).mkdir(parents=True, exist_ok=True)
    for name in PLATFORMS:
        install_platform(core_dir, name)
    install_scons(core_dir, scons_version, pio_version, requirement)
    write_appstate(core_dir, pio_core_version)
    stamp.write_text(json.dumps(dict(extra, digest=digest), indent=2) + "\n", encoding="utf8")
    log("prepared %s in %.2f s" % (core_dir, time.monotonic() - t0))
    return True


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--core-dir",
        default=os.environ.get("BIKECTL_PIO_CORE_DIR", str(REPO / ".pio-core")),
        help="PlatformIO core directory to prepare (default: %(default)s)",
    )
    ap.add_argument("--force", action="store_true", help="reinstall even when up to date")
    args = ap.parse_args(argv)
    try:
        prepare(args.core_dir, force=args.force)
    except PrepareError as exc:
        print("pio-offline: error: %s" % exc, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
