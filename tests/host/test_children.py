"""No child outlives its command (bikectl.children): each command that starts one (vuno, hil, demo, flash's
avrdude, vbike) is stopped by a signal while its child runs, and afterwards none of its descendants is left.
Plus the helper itself: an exception, a signal, and the parent's SIGKILL (PR_SET_PDEATHSIG)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from board_helpers import free_running, uno_build

REPO = Path(__file__).resolve().parents[2]
BIKECTL = Path(sys.executable).with_name("bikectl")


def _stat(pid: int):
    """(ppid, comm, state, starttime) of a live process, None when it is gone."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    comm = raw[raw.index("(") + 1:raw.rindex(")")]
    rest = raw[raw.rindex(")") + 2:].split()
    return int(rest[1]), comm, rest[0], int(rest[19])


def descendants(pid: int) -> dict:
    """{pid: (comm, starttime)} of every process below pid, now."""
    kids = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            st = _stat(int(d.name))
            if st:
                kids.setdefault(st[0], []).append((int(d.name), st[1], st[3]))
    out, todo = {}, [pid]
    while todo:
        for child, comm, start in kids.get(todo.pop(), []):
            out[child] = (comm, start)
            todo.append(child)
    return out


def still_running(procs: dict) -> dict:
    """The ones of procs (from descendants()) that still exist as the same process, zombies excluded."""
    left = {}
    for pid, (comm, start) in procs.items():
        st = _stat(pid)
        if st and st[3] == start and st[2] != "Z":
            left[pid] = comm
    return left


def start(args, **kw):
    """bikectl ARGS in a session of its own, SIGINT at its default (a test run may ignore it: nohup)."""
    env = dict(os.environ, MPLBACKEND="Agg")
    env.pop("DISPLAY", None)
    return subprocess.Popen([str(BIKECTL), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), **kw)


def wait_for_child(proc, names, timeout=120.0) -> dict:
    """Poll until a descendant named one of `names` runs; returns all descendants seen until then."""
    seen = {}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        now = descendants(proc.pid)
        seen.update(now)
        if any(comm in names for comm, _ in now.values()):
            return seen
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    out, err = proc.communicate()
    raise AssertionError(f"no {names} under bikectl {proc.args[1:]} (exit {proc.returncode}): {err[-800:]}")


def stop_and_check(proc, seen, sig, expect_rc):
    # include what started in the last moment
    seen.update(descendants(proc.pid))
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError(f"bikectl did not end on {signal.Signals(sig).name}")
    deadline = time.monotonic() + 2.0
    while still_running(seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not still_running(seen), f"left behind after {signal.Signals(sig).name}: {still_running(seen)}; {err}"
    assert proc.returncode == expect_rc, (proc.returncode, err[-800:])
    return err


@pytest.fixture(scope="module")
def spin_elf(tmp_path_factory):
    out = tmp_path_factory.mktemp("children") / "spin.elf"
    subprocess.run(["avr-gcc", "-mmcu=atmega328p", "-DF_CPU=16000000UL", "-Os", "-o", str(out),
                    str(REPO / "tests" / "hil_sim" / "vuno" / "fw" / "spin.c")], check=True)
    return out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_vuno_leaves_no_simulator(spin_elf, sig):
    p = start(["vuno", "--firmware", str(spin_elf)])
    seen = wait_for_child(p, {"vuno"})
    assert p.stdout.readline().startswith("/dev/pts/")
    err = stop_and_check(p, seen, sig, 0)     # `bikectl vuno` ends on a signal as on Ctrl-C: a normal stop
    assert "vuno: exit 0 (signal)" in err


def test_hil_leaves_no_simulator(tmp_path_factory):
    elf = uno_build(tmp_path_factory.getbasetemp(), "uno_hil").elf
    p = start(["hil", "case1", "--firmware", str(elf)])
    seen = wait_for_child(p, {"vuno"})
    time.sleep(0.5)                                   # in the middle of the run
    stop_and_check(p, seen, signal.SIGTERM, 128 + signal.SIGTERM)


def test_flash_leaves_no_avrdude(tmp_path_factory):
    hexfile = uno_build(tmp_path_factory.getbasetemp(), "uno").hex
    with free_running(bootloader=True) as uno:
        p = start(["flash", "--port", uno.port, "--hex", str(hexfile), "--no-check"])
        seen = wait_for_child(p, {"avrdude"})
        time.sleep(1.0)                               # avrdude is writing
        stop_and_check(p, seen, signal.SIGTERM, 128 + signal.SIGTERM)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_vbike_leaves_no_simulator(tmp_path_factory, sig):
    """`bikectl vbike` ends on a signal as on Ctrl-C, a normal end (exit 0), its virtual UNO stopped."""
    elf = uno_build(tmp_path_factory.getbasetemp(), "uno").elf
    p = start(["vbike", "--firmware", str(elf)])
    seen = wait_for_child(p, {"vuno"})
    assert p.stdout.readline().startswith("/dev/pts/")
    stop_and_check(p, seen, sig, 0)


def test_demo_leaves_no_simulator_nor_avrdude(tmp_path):
    p = start(["demo", "--no-show", "--out", str(tmp_path / "demo")], cwd=str(REPO))
    seen = wait_for_child(p, {"avrdude"}, timeout=300)   # after the reference run and the build
    assert any(comm == "vuno" for comm, _ in seen.values())
    stop_and_check(p, seen, signal.SIGTERM, 128 + signal.SIGTERM)


# ---------------------------------------------------------------- the helper
HELPER = textwrap.dedent("""
    import os, sys, time
    from bikectl import children
    children.signals_raise()
    p = children.popen(["sleep", "300"])
    print(p.pid, flush=True)
    try:
        if sys.argv[1] == "raise":
            raise RuntimeError("boom")
        time.sleep(300)
    finally:
        if sys.argv[1] != "bare":
            children.stop_all()
""")


@pytest.mark.parametrize("how", ["raise", "SIGTERM", "SIGHUP", "SIGKILL"])
def test_helper_stops_its_child(how):
    """An exception or a signal runs the clean-up; SIGKILL runs nothing and the kernel's PR_SET_PDEATHSIG
    stops the child."""
    p = subprocess.Popen([sys.executable, "-c", HELPER, "raise" if how == "raise" else "bare"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    child = int(p.stdout.readline())
    st = _stat(child)
    assert st and st[1] == "sleep"
    if how != "raise":
        p.send_signal(getattr(signal, how))
    p.communicate(timeout=30)
    deadline = time.monotonic() + 3.0
    while still_running({child: (st[1], st[3])}) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not still_running({child: (st[1], st[3])}), f"sleep {child} left behind after {how}"


def test_a_signal_ignored_by_the_caller_stays_ignored():
    """nohup's SIGHUP: the caller asked to survive the hangup."""
    code = "from bikectl import children; import signal, os; children.signals_raise(); os.kill(os.getpid(), signal.SIGHUP); print('alive')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30,
                       preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    assert r.stdout.strip() == "alive", r.stderr


def test_main_called_in_process_leaves_the_callers_children_and_handlers_alone(capsys):
    """cli.main() inside another program (the tests do it): only the command's own children are stopped,
    and the signal handlers are the caller's again afterwards."""
    from bikectl import children, cli
    before = signal.getsignal(signal.SIGTERM)
    mine = children.popen(["sleep", "60"])
    try:
        assert cli.main(["ports", "--json"]) == 0
        assert mine.poll() is None
        assert signal.getsignal(signal.SIGTERM) is before
    finally:
        children.stop(mine)
