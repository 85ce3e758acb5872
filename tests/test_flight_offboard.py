"""End to end: the Offboard client flies planned paths against `octopilot sim` (a separate
process, sped up) over loopback UDP on ephemeral ports, and aborts cleanly on faults."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from octopilot.cli import main  # noqa: E402
from octopilot.collision import CollisionChecker  # noqa: E402
from octopilot.errors import CommandRejectedError, FlightError, VehicleTimeoutError  # noqa: E402
from octopilot.flight import TRACKING_ERROR_BOUND, FlightAbortedError, fly_path  # noqa: E402
from octopilot.flight.follow import polyline_distance  # noqa: E402
from octopilot.flight.log import read_flight_log  # noqa: E402
from octopilot.flight.offboard import OffboardClient  # noqa: E402
from octopilot.occupancy import OccupancyMap  # noqa: E402
from octopilot.planners import available_planners, make_planner  # noqa: E402

SPEEDUP = 4.0
RATE = 50.0  # Hz wall: 12.5 Hz of sim time at the speed-up, well above PX4's 2 Hz
RADIUS = 0.3
START, GOAL = (0.0, -1.5, 1.0), (4.0, 1.5, 1.5)


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Sim:
    """`octopilot sim` in its own process on ephemeral loopback ports."""

    def __init__(self, *flags: str) -> None:
        self.client_port = free_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "octopilot", "sim", "--bind", "127.0.0.1:0",
             "--target", f"127.0.0.1:{self.client_port}", "--speedup", str(SPEEDUP), *flags],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()  # printed once the socket is bound
        assert line.startswith("octopilot sim:"), (line, self.proc.stderr.read())
        self.url = f"udpin:127.0.0.1:{self.client_port}"

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)


@pytest.fixture
def sim_factory():
    sims = []

    def make(*flags):
        s = Sim(*flags)
        sims.append(s)
        return s

    yield make
    for s in sims:
        s.kill()


@pytest.fixture(scope="module")
def door_world(tmp_path_factory):
    """A wall at x 1.5..1.7 with a 1 m door at y -0.5..0.5, as a checker and a .bt file."""
    m = OccupancyMap.from_boxes([(1.5, 1.7, -3, -0.5, 0, 3), (1.5, 1.7, 0.5, 3, 0, 3)],
                                resolution=0.1, bounds=[-1, 5, -3, 3, 0, 3])
    bt = m.save(tmp_path_factory.mktemp("door") / "door.bt")
    return CollisionChecker(m, RADIUS), bt


def planner_name() -> str:
    names = available_planners()
    return "thetastar" if "thetastar" in names else "astar"


@pytest.fixture(scope="module")
def door_path(door_world):
    chk, _ = door_world
    res = make_planner(planner_name(), chk).solve(START, GOAL)
    assert res, res.message
    return np.array(res.path)


def test_plan_fly_land_in_the_door_world(door_world, door_path, sim_factory, tmp_path):
    chk, _ = door_world
    sim = sim_factory()
    log = tmp_path / "flight.csv"
    r = fly_path(door_path, chk, connect=sim.url, log_path=log, setpoint_rate=RATE)
    assert r.goal_error <= 0.2
    assert r.max_deviation <= TRACKING_ERROR_BOUND
    assert r.min_clearance >= RADIUS - TRACKING_ERROR_BOUND
    # through the door, not around the wall
    assert r.track[:, 1].min() > -3 and r.track[:, 1].max() < 3
    # the log holds the whole flight: on the ground disarmed, armed, in the air, down again
    a = read_flight_log(log)
    assert len(a["t"]) > 50
    assert a["armed"][0] == 0
    assert a["landed_state"][a["landed_state"] > 0][0] == 1  # on the ground before arming
    assert a["armed"][-1] == 0 and a["landed_state"][-1] == 1 and a["mode"][-1] == "AUTO.LAND"
    armed = np.flatnonzero(a["armed"])
    assert np.all(np.diff(armed) == 1)  # armed once, continuously
    assert a["z"].max() >= GOAL[2] - 0.2
    for phase in ("prestream", "offboard", "follow", "land"):
        assert phase in set(a["phase"])
    assert np.diff(a["time_boot_ms"]).max() < 500  # no hole in the position record
    # every setpoint streamed was on the verified take-off column or path
    sp = np.stack([a["sp_x"], a["sp_y"], a["sp_z"]], axis=1)
    sp = sp[np.isfinite(sp).all(axis=1)]
    assert polyline_distance(sp, r.trajectory.points).max() < 1e-3
    # the landed vehicle is below the goal
    last = np.array([a["x"][-1], a["y"][-1], a["z"][-1]])
    assert np.linalg.norm(last[:2] - np.array(GOAL[:2])) <= 0.2 and last[2] < 0.05


def test_vehicle_killed_mid_flight(door_world, door_path, sim_factory):
    chk, _ = door_world
    sim = sim_factory()
    killed = {}

    def kill_once(follower, state):
        if "t" not in killed and follower.s > 2.0:
            sim.kill()
            killed["t"] = time.monotonic()

    with pytest.raises(FlightAbortedError, match="lost the vehicle") as err:
        fly_path(door_path, chk, connect=sim.url, setpoint_rate=RATE, on_step=kill_once)
    assert "t" in killed
    assert time.monotonic() - killed["t"] < 3.0  # the issue: abort within 3 s
    assert not err.value.landed


def test_setpoint_thread_stall_leaves_offboard(door_world, door_path, sim_factory):
    chk, _ = door_world
    sim = sim_factory()
    client = OffboardClient(sim.url, setpoint_rate=RATE)
    stalled = threading.Event()

    def stall_once(follower, state):
        if not stalled.is_set() and follower.s > 2.0:
            stalled.set()
            # hold the gate the streamer needs for each setpoint: 0.75 s wall = 3 s sim,
            # beyond COM_OF_LOSS_T = 1 s
            threading.Thread(target=_hold, args=(client._stream_gate, 0.75), daemon=True).start()

    with pytest.raises(FlightAbortedError, match=r"left Offboard \(now AUTO.LOITER\)") as err:
        fly_path(door_path, chk, client=client, on_step=stall_once)
    assert stalled.is_set()
    assert err.value.landed  # held, then landed with MAV_CMD_NAV_LAND


def _hold(lock, seconds):
    with lock:
        time.sleep(seconds)


def test_position_stream_lost_holds_then_lands(door_world, door_path, sim_factory):
    chk, _ = door_world
    # the estimator "fails" 12 s of sim time after boot (about 3 s of wall time), mid-path
    sim = sim_factory("--drop-position-after", "12")
    with pytest.raises(FlightAbortedError,
                       match=r"no LOCAL_POSITION_NED.*held, then landed") as err:
        fly_path(door_path, chk, connect=sim.url, setpoint_rate=RATE)
    assert err.value.landed


def test_offboard_rejected(door_world, door_path, sim_factory):
    chk, _ = door_world
    sim = sim_factory("--reject-offboard")
    with pytest.raises(CommandRejectedError,
                       match=r"MAV_CMD_DO_SET_MODE to OFFBOARD \(176\).*result 1 "
                             r"\(TEMPORARILY_REJECTED\)"):
        fly_path(door_path, chk, connect=sim.url, setpoint_rate=RATE)


def test_arming_rejected(door_world, door_path, sim_factory):
    chk, _ = door_world
    sim = sim_factory("--reject-arm")
    with pytest.raises(CommandRejectedError,
                       match=r"MAV_CMD_COMPONENT_ARM_DISARM \(arm\) \(400\).*result 1 "
                             r"\(TEMPORARILY_REJECTED\).*preflight"):
        fly_path(door_path, chk, connect=sim.url, setpoint_rate=RATE)


def test_command_without_ack_retries_then_names_the_command(sim_factory):
    sim = sim_factory()
    client = OffboardClient(sim.url, setpoint_rate=RATE, command_timeout=0.2, command_retries=2)
    with client:
        os.kill(sim.proc.pid, signal.SIGSTOP)  # the vehicle freezes: no ACK will come
        try:
            with pytest.raises(VehicleTimeoutError,
                               match=r"MAV_CMD_SET_MESSAGE_INTERVAL \(511\): no COMMAND_ACK "
                                     r"after 2 tries"):
                client.set_message_interval(32, 20.0)
        finally:
            os.kill(sim.proc.pid, signal.SIGCONT)
        client.set_message_interval(32, 20.0)  # thawed: acknowledged again


def test_no_heartbeat_times_out(door_world, door_path):
    chk, _ = door_world
    url = f"udpin:127.0.0.1:{free_port()}"  # nobody sends there
    with pytest.raises(VehicleTimeoutError, match="no HEARTBEAT from a PX4 autopilot"):
        fly_path(door_path, chk, connect=url, heartbeat_timeout=0.5)


def test_unsafe_path_is_refused_before_connecting(door_world):
    chk, _ = door_world
    from octopilot.flight import FlightPlanError

    # through the wall; the connect string is never used
    with pytest.raises(FlightPlanError, match="not collision-free"):
        fly_path([[0, -1.5, 1.0], [4, -1.5, 1.0]], chk, connect="udpin:127.0.0.1:1")


def test_cli_fly_path_json(door_world, sim_factory, tmp_path, capsys):
    _, bt = door_world
    path_json = tmp_path / "path.json"
    assert main(["plan", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5",
                 "--planner", planner_name(), "--radius", str(RADIUS),
                 "-o", str(path_json)]) == 0
    assert json.loads(path_json.read_text())["radius"] == RADIUS
    sim = sim_factory()
    log = tmp_path / "f.csv"
    png = tmp_path / "flight.png"
    code = main(["fly", str(bt), "--path", str(path_json), "--connect", sim.url,
                 "--setpoint-rate", str(RATE), "--log", str(log), "--plot", str(png)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "max distance track to path" in out and "min clearance of the track" in out
    assert len(read_flight_log(log)["t"]) > 50
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv,msg", [
    (["--start", "0,-1.5,1"], "needs --start and --goal"),
    (["--path", "nope.json"], "cannot read --path"),
    (["--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--speed", "0"], "--speed must be > 0"),
    (["--start", "0,-1.5,1", "--goal", "4,1.5"], "--goal needs 3"),
    (["--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--planner", "nope"], "unknown planner"),
])
def test_cli_fly_bad_input(door_world, argv, msg, capsys):
    _, bt = door_world
    assert main(["fly", str(bt), *argv, "--heartbeat-timeout", "0.2",
                 "--connect", f"udpin:127.0.0.1:{free_port()}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("octopilot: error:") and msg in err, err


def test_ctrl_c_holds_then_lands(door_world, door_path, sim_factory):
    chk, _ = door_world
    sim = sim_factory()

    def interrupt(follower, state):
        if follower.s > 2.0:
            raise KeyboardInterrupt

    with pytest.raises(FlightAbortedError, match=r"interrupted \(Ctrl-C\); held, then landed") \
            as err:
        fly_path(door_path, chk, connect=sim.url, setpoint_rate=RATE, on_step=interrupt)
    assert err.value.landed


def test_client_reads_bit_packed_params(sim_factory):
    sim = sim_factory()
    with OffboardClient(sim.url, setpoint_rate=RATE) as client:
        assert client.get_param("MAV_SYS_ID") == 1
        assert isinstance(client.get_param("COM_OBL_RC_ACT"), int)
        assert client.get_param("COM_OF_LOSS_T") == pytest.approx(1.0)
        st = client.wait_position()
        assert st.mode == "AUTO.LOITER" and not st.armed


@pytest.mark.parametrize("argv,msg", [
    (["--bind", "nohost"], "--bind must be HOST:PORT"),
    (["--target", "127.0.0.1:99999"], "port must be a number 1..65535"),
    (["--speedup", "0"], "speedup must be in (0, 50]"),
    (["--duration", "-1"], "--duration must be > 0"),
])
def test_cli_sim_bad_input(argv, msg, capsys):
    assert main(["sim", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("octopilot: error:") and msg in err, err


def test_cli_sim_runs_for_a_duration(capsys):
    port = free_port()
    assert main(["sim", "--bind", f"127.0.0.1:{port}", "--target", "127.0.0.1:9",
                 "--speedup", "10", "--duration", "1"]) == 0
    assert f"udp 127.0.0.1:{port}" in capsys.readouterr().out


def test_clear_error_without_pymavlink(monkeypatch, capsys):
    # pymavlink is an optional extra: its absence is one clear line, not a traceback
    monkeypatch.setitem(sys.modules, "pymavlink", None)
    monkeypatch.setitem(sys.modules, "pymavlink.dialects.v20", None)
    monkeypatch.setitem(sys.modules, "pymavlink.mavutil", None)
    assert main(["sim", "--bind", "127.0.0.1:0", "--duration", "1"]) == 2
    assert "needs pymavlink" in capsys.readouterr().err
    with pytest.raises(FlightError, match="needs pymavlink"):
        OffboardClient(f"udpin:127.0.0.1:{free_port()}").connect()
