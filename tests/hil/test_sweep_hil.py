"""`bikectl sweep --hil`: the firmware in the loop per point, one virtual UNO per worker reused across points,
the same bits in this process, a process pool and a Dask LocalCluster (issue 14, part 4)."""
import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest

from hil_sim import sweep
from hil_sim.hil import VunoHil, VunoPeripherals, run_hil
from hil_sim.scenario import get_scenario
from hil_sim.vuno import VirtualUno

pytestmark = [pytest.mark.hil, pytest.mark.vuno]

SHORT = replace(get_scenario("case1"), duration_s=0.3)       # a few short points: 1 s held start + 0.3 s


def fingerprint(res):
    h = hashlib.sha256()
    for k in sorted(res.trajectory.columns):
        h.update(np.ascontiguousarray(res.trajectory[k]).tobytes())
    h.update(json.dumps([res.stats, res.safety], sort_keys=True, default=str).encode())
    return h.hexdigest()


@pytest.mark.parametrize("kind", ["frames", "peripherals"])
def test_a_power_cycled_virtual_uno_gives_a_fresh_ones_bits(hil_elf, bike_elf, kind):
    """A sweep worker keeps one virtual UNO and power-cycles it before each run: after runs that latched a
    fault and moved the encoder, the next run is bit for bit the run of a new process."""
    cls, elf = (VunoHil, hil_elf) if kind == "frames" else (VunoPeripherals, bike_elf)
    fw = cls(elf)
    try:
        fresh = fingerprint(run_hil(SHORT, fw, "fis"))
    finally:
        fw.close()
    with VirtualUno(elf) as uno:
        for pre in ("i2c_failure", "encoder_glitch"):
            sc = replace(get_scenario(f"hil_sim/fault_scenarios/{pre}.toml"), duration_s=0.3)
            run_hil(sc, cls(uno=uno), "critic")
            uno.power_cycle()
        assert fingerprint(run_hil(SHORT, cls(uno=uno), "fis")) == fresh


def test_eight_points_bit_equal_serial_pool_and_dask_local_cluster(hil_elf):
    """8 points with the firmware in the loop: this process, a process pool of 2 and a
    distributed.LocalCluster of 2 workers give the same rows bit for bit, and a point's row holds the
    metrics `bikectl hil` computes for it on a fresh virtual UNO."""
    points = sweep.grid_points([sweep.parse_axis("speed_kmh=8,12"), sweep.parse_axis("phi0_deg=-12,-6"),
                                sweep.parse_axis("sensor_noise_scale=0.5,1")])
    assert len(points) == 8
    kw = dict(progress=False, hil="frames", firmware={"hil": hil_elf})
    serial = sweep.run_sweep(SHORT, points, ["critic"], jobs=1, executor="serial", **kw)
    pool = sweep.run_sweep(SHORT, points, ["critic"], jobs=2, executor="pool", **kw)
    dask = sweep.run_sweep(SHORT, points, ["critic"], jobs=2, executor="dask", **kw)
    assert serial == pool == dask
    assert {r["engine"] for r in serial} == {"hil"} and all(r["outcome"] != "error" for r in serial)
    sha = hashlib.sha256(open(hil_elf, "rb").read()).hexdigest()
    assert {r["firmware_sha256"] for r in serial} == {sha}
    fw = VunoHil(hil_elf)
    try:
        res = run_hil(sweep.point_scenario(SHORT, points[3], "critic"), fw, "critic")
    finally:
        fw.close()
    row = serial[3]
    assert (row["rms_error_deg"], row["max_abs_roll_deg"], row["balanced"], row["late_ticks"]) == \
        (res.metrics.rms_error_deg, res.metrics.max_abs_roll_deg, res.metrics.balanced, res.stats["late_ticks"])


def test_compare_reference_and_not_applicable_beside_the_firmware(hil_elf):
    rows = sweep.run_sweep(SHORT, [{"speed_kmh": 10.0, "fault": "i2c_failure"}], ["critic", "lqr"], jobs=1,
                           progress=False, hil="frames", compare_reference=True, firmware={"hil": hil_elf})
    by = {(r["engine"], r["controller"]): r for r in rows}
    assert by[("hil", "lqr")]["outcome"] == "not_applicable"
    assert by[("reference_motor", "critic")]["outcome"] == "not_applicable"      # a firmware-side fault
    fw = by[("hil", "critic")]
    assert fw["outcome"] in ("success", "failed") and fw["fault_latched"] is False   # the fault is at 2 s: past 0.3 s
    s = sweep.summary(rows)
    assert s["lqr (hil)"]["not_applicable"] == 1 and s["critic (hil)"]["runs"] == 1
