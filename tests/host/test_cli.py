import subprocess
import sys

from bikectl.cli import build_parser


def test_help_lists_every_registered_command():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    out = subprocess.run([sys.executable, "-m", "bikectl.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for name in sub.choices:
        assert name in out.stdout
        h = subprocess.run([sys.executable, "-m", "bikectl.cli", name, "--help"], capture_output=True, text=True)
        assert h.returncode == 0, h.stderr
