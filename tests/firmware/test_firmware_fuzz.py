"""The structure-aware fuzz in CI (bikectl.bench_fuzz; `bikectl bench fuzz --seconds N` is the longer soak):
the bike build on the virtual UNO, through its pty, for a bounded time, with valid-CRC frames of every host
-> firmware message (random and adversarial payloads, no ARM, no REBOOT) and frames its parser must reject.
bench_fuzz.run raises on the first broken rule: a request not answered, a reset, ARMED, the motor pins
driven, a parameter outside its limits, a byte lost, the firmware's rx_rejected not the fuzz's count."""
import pytest

from bikectl import bench_fuzz
from bikectl.protocol.fuzz import TO_FW
from firmware_vuno import build_firmware

pytestmark = pytest.mark.vuno

SECONDS = 40.0     # wall time: a few thousand chunks on a loaded 2-core machine


@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    return build_firmware("uno", tmp_path_factory.mktemp("fw_fuzz"))


def test_fuzz_on_the_virtual_uno(fw):
    r = bench_fuzz.run(fw.elf, seconds=SECONDS, seed=15)
    print(bench_fuzz.format_result(r))
    assert r["chunks"] >= 500, r
    assert set(r["sent"]) == {m.name for m in TO_FW} and min(r["sent"].values()) >= 20, r["sent"]
    assert r["fw_rx_rejected"] == r["frames_rejected"] % 65536 and r["frames_rejected"] > 100
    assert r["rx_overflows"] == 0 and r["max_duty"] == 0.0 and r["host_decoder_rejected"] == 0
    assert r["stack_bound_free"] >= 400, r                  # the floor of test_firmware_stack.py, fuzzed
    # the firmware both took and refused requests of each kind that has a choice
    outcomes = set(r["outcomes"])
    for request, ok in (("PARAM_SET", "PARAM_VALUE"), ("COMMAND", "ACK"), ("CONSEQUENTS_GET", "CONSEQUENTS")):
        assert f"{request} -> {ok}" in outcomes and any(o.startswith(request) and not o.endswith(ok)
                                                        for o in outcomes), (request, outcomes)


def test_bench_fuzz_command_prints_frames_bytes_and_outcomes(fw, capsys):
    import json

    from bikectl import cli
    assert cli.main(["bench", "fuzz", "--seconds", "3", "--firmware", str(fw.elf), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["frames"] > 0 and r["bytes"] > 0 and r["outcomes"] and r["fw_rx_rejected"] == r["frames_rejected"]
    assert cli.main(["bench", "fuzz", "--seconds", "1", "--firmware", str(fw.elf)]) == 0
    out = capsys.readouterr().out
    assert "frames (" in out and "bytes" in out and "outcomes (request -> reply):" in out
