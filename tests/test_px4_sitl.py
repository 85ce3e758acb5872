"""`octopilot fly` against the real PX4 autopilot (SITL with its SIH quadrotor), judged on SIH's
ground truth: the door flight of issue 10 with GPS (refused before arming) and with external
vision (refused for a 0.4 m vehicle, flown for a 0.2 m one), and the faults: PX4 killed in
flight, the vision source going silent, no position estimate at all.

Each test starts its own PX4 instance (`../shared/px4-sitl/run.sh INSTANCE WORKDIR`, fresh
WORKDIR: default parameters, or the parameters `fly --vision` sets) and stops it by its PID.
They skip only where the PX4 SITL folder is absent. More flights: `benchmarks/bench_flight.py
--px4`.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pymavlink")
pytest.importorskip("pymap3d")

from conftest import UdpRelay  # noqa: E402
from octopilot.flight.log import read_flight_log  # noqa: E402
from octopilot.flight.sim import free_udp_port  # noqa: E402
from octopilot.flight.sitl import PX4SITL, TRUTH_PORT  # noqa: E402
from octopilot.occupancy import OccupancyMap  # noqa: E402

START, GOAL = "0,0,1", "0.5,6,1.5"
DOOR = (-0.1, 1.1)  # the 1.2 m door in the wall at y 3..3.1


@pytest.fixture(scope="module")
def door_bt(tmp_path_factory) -> Path:
    """Issue 10's map: a 0.1 m wall at y = 3 with a 1.2 m door, at 0.05 m."""
    m = OccupancyMap.from_boxes([(-3, DOOR[0], 3, 3.1, 0, 3), (DOOR[1], 4, 3, 3.1, 0, 3)],
                                resolution=0.05, bounds=[-3, 4, -1, 7, 0, 3])
    return m.save(tmp_path_factory.mktemp("px4door") / "door.bt")


@pytest.fixture(scope="module")
def vision_params(px4_root, door_bt, tmp_path_factory) -> Path:
    """The parameters.bson of a PX4 that `fly --vision` has set up (EKF2 for vision, SIH's IMU
    and controller): made once by running `fly --vision` on a fresh PX4, which sets them,
    stores them, and stops with the restart PX4 needs for EKF2_HGT_REF."""
    work = tmp_path_factory.mktemp("px4-vision-params")
    sitl = PX4SITL(px4_root, 5, work).start()
    try:
        r = fly([str(door_bt), "--start", START, "--goal", GOAL, "--radius", "0.2"],
                vision=sitl.truth_url, sitl=sitl, check=False)
    finally:
        sitl.stop()
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert err[-1].startswith("octopilot: error: PX4 was set up for external vision ("), err
    assert "EKF2_HGT_REF 1 -> 3" in err[-1] and "restart" in err[-1]
    assert (work / "parameters.bson").is_file()
    return work / "parameters.bson"


def fly(map_args: list[str], *, sitl: PX4SITL, vision: str | None = None,
        truth: str | None = "auto", args: list[str] = (), check: bool = True,
        popen: bool = False):
    cmd = [sys.executable, "-m", "octopilot", "fly", *map_args, "--connect", sitl.offboard_url,
           *args]
    if truth == "auto":
        truth = sitl.truth_url
    if truth:
        cmd += ["--truth", truth]
    if vision:
        cmd += ["--vision", vision]
    if popen:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if check:
        assert r.returncode == 0, r.stdout + r.stderr
    return r


def vision_sitl(px4_root: Path, params: Path, instance: int, tmp_path: Path) -> PX4SITL:
    work = tmp_path / f"px4-{instance}"
    work.mkdir()
    shutil.copy(params, work / "parameters.bson")
    return PX4SITL(px4_root, instance, work).start(wait_ready=False)


def one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("octopilot: error:")]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr, stderr
    return lines[0]


def wait_airborne(log: Path, proc: subprocess.Popen, height: float = 0.8,
                  timeout: float = 120.0) -> None:
    """Until the flight log shows the vehicle following the path above ``height``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()
        if log.is_file():
            try:
                a = read_flight_log(log)
            except Exception:  # noqa: BLE001 - a row half written
                a = None
            if a is not None and len(a["t"]):
                up = (a["phase"] == "follow") & (a["z"] > height)
                if up.sum() > 10:
                    return
        time.sleep(0.2)
    pytest.fail("the vehicle never got airborne")


def test_gps_door_flight_is_refused_before_arming(px4_root, door_bt, tmp_path):
    # started at once: fly waits for PX4's GPS estimate, reads its accuracy, and refuses
    sitl = PX4SITL(px4_root, 6, tmp_path / "px4").start(wait_ready=False)
    try:
        r = fly([str(door_bt), "--start", START, "--goal", GOAL, "--radius", "0.4",
                 "--speed", "1.0"], sitl=sitl, check=False)
        out = sitl.output()
    finally:
        sitl.cleanup()
    assert r.returncode == 2, r.stdout + r.stderr
    err = one_error_line(r.stderr)
    assert "refusing to take off" in err and "expected tracking error" in err, err
    assert "gps" in err and "--vision" in err, err  # both figures and the way out
    kept = float(err.split("leaves ")[1].split()[0])
    need = float(err.split("expected tracking error ")[1].split()[0])
    assert kept < 0.2 < 1.0 < need
    assert "gps navigation" in r.stdout
    assert "Armed by external command" not in out  # it never took off


def test_vision_door_flight_refused_for_04_flown_for_02(px4_root, door_bt, vision_params,
                                                        tmp_path):
    sitl = vision_sitl(px4_root, vision_params, 7, tmp_path)
    try:
        # the 0.4 m vehicle: the door leaves 0.16 m, less than PX4's tracking error with vision
        r = fly([str(door_bt), "--start", START, "--goal", GOAL, "--radius", "0.4"],
                sitl=sitl, vision=sitl.truth_url, check=False)
        assert r.returncode == 2, r.stdout + r.stderr
        err = one_error_line(r.stderr)
        assert "refusing to take off: the narrowest passage of the path, at (" in err, err
        y = float(err.split("at (")[1].split(",")[1])
        assert 2.7 < y < 3.4  # the door
        assert "Armed by external command" not in sitl.output()
        # a 0.2 m vehicle keeps the margin: flown, judged on the truth
        log = tmp_path / "flight.csv"
        r = fly([str(door_bt), "--start", START, "--goal", GOAL, "--radius", "0.2",
                 "--log", str(log)], sitl=sitl, vision=sitl.truth_url)
    finally:
        sitl.stop()
    line = next(t for t in r.stdout.splitlines() if t.startswith("flight:"))
    assert "(true)" in line, line
    clearance = float(line.split("min clearance of the track ")[1].split()[0])
    landed = float(line.split("landed ")[1].split()[0])
    assert clearance >= 0.2, line
    assert landed <= 0.2, line
    a = read_flight_log(log)
    true = np.stack([a["true_x"], a["true_y"], a["true_z"]], axis=1)
    assert np.isfinite(true[a["armed"] == 1]).all()  # the truth beside every estimate
    assert true[:, 1].max() > 5.5  # through the door to the goal
    assert np.isfinite(a["acc_h"]).any()  # EKF2's accuracy read all along


def test_px4_killed_mid_flight_aborts_within_3_s(px4_root, door_bt, vision_params, tmp_path):
    sitl = vision_sitl(px4_root, vision_params, 8, tmp_path)
    log = tmp_path / "flight.csv"
    proc = fly([str(door_bt), "--start", START, "--goal", GOAL, "--radius", "0.2", "--log",
                str(log)], sitl=sitl, vision=sitl.truth_url, popen=True)
    try:
        wait_airborne(log, proc)
        sitl.kill()
        t_kill = time.monotonic()
        _, stderr = proc.communicate(timeout=30)
        took = time.monotonic() - t_kill
    finally:
        if proc.poll() is None:
            proc.kill()
        sitl.stop()
    assert proc.returncode == 2
    err = one_error_line(stderr)
    assert "flight aborted" in err and "lost the vehicle" in err, err
    assert took <= 3.5, f"fly took {took:.1f} s to give up on a dead autopilot"


def test_vision_source_stopping_mid_flight_lands(px4_root, door_bt, vision_params, tmp_path):
    sitl = vision_sitl(px4_root, vision_params, 9, tmp_path)
    vision_port, truth_port = free_udp_port(), free_udp_port()
    relay = UdpRelay(TRUTH_PORT + 9, [vision_port, truth_port], cuttable={vision_port})
    log = tmp_path / "flight.csv"
    proc = fly([str(door_bt), "--start", START, "--goal", GOAL, "--radius", "0.2", "--log",
                str(log)], sitl=sitl, vision=f"udpin:127.0.0.1:{vision_port}",
               truth=f"udpin:127.0.0.1:{truth_port}", popen=True)
    try:
        wait_airborne(log, proc)
        relay.cut()
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        relay.close()
        sitl.stop()
    assert proc.returncode == 2
    err = one_error_line(stderr)
    assert "vision source" in err and "went silent" in err, err
    assert "landed" in err, err
    a = read_flight_log(log)
    true_z = a["true_z"][np.isfinite(a["true_z"])]
    assert true_z.max() > 0.8 and true_z[-1] < 0.1  # it was flying, and it came down


def test_no_position_estimate_is_a_clear_error(px4_root, door_bt, vision_params, tmp_path):
    # a PX4 set up for vision, but no vision feed: no estimate, fly says so and never arms
    sitl = vision_sitl(px4_root, vision_params, 4, tmp_path)
    try:
        r = fly([str(door_bt), "--start", START, "--goal", GOAL, "--radius", "0.2",
                 "--estimate-timeout", "6"], sitl=sitl, check=False)
        out = sitl.output()
    finally:
        sitl.stop()
    assert r.returncode == 2
    err = one_error_line(r.stderr)
    assert "no position estimate to fly on after 6 s" in err, err
    assert "Armed by external command" not in out
