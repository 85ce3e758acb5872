"""End to end: the Offboard client flies planned paths against `octopilot sim` (a separate
process, sped up) over loopback UDP on ephemeral ports, and aborts cleanly on faults; with
`octopilot sim --map` it lands on a pillar top and reports a crash."""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from octopilot.cli import main  # noqa: E402
from octopilot.collision import CollisionChecker  # noqa: E402
from octopilot.errors import CommandRejectedError, FlightError, VehicleTimeoutError  # noqa: E402
from octopilot.flight import (  # noqa: E402
    TRACKING_ERROR_BOUND,
    FlightAbortedError,
    fly_path,
    mission,  # noqa: E402
)
from octopilot.flight.follow import polyline_distance  # noqa: E402
from octopilot.flight.log import read_flight_log  # noqa: E402
from octopilot.flight.offboard import (  # noqa: E402
    TYPE_MASK_POSITION_VELOCITY_YAW,
    OffboardClient,
)
from octopilot.flight.sim import SimProcess, free_udp_port  # noqa: E402
from octopilot.occupancy import OccupancyMap  # noqa: E402
from octopilot.planners import available_planners, make_planner  # noqa: E402
from octopilot.testzone import SCENARIOS, test_zone_map  # noqa: E402

SPEEDUP = 4.0
RATE = 50.0  # Hz wall: 12.5 Hz of sim time at the speed-up, well above PX4's 2 Hz
RADIUS = 0.3
START, GOAL = (0.0, -1.5, 1.0), (4.0, 1.5, 1.5)
# 3 m east, a right angle, 3 m north, at 1 m; what its flight is held to: position-only
# setpoints leave the path by 0.12..0.14 m there (they trail the vehicle by v / MPC_XY_P)
RIGHT_ANGLE = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.0], [3.0, 3.0, 1.0]])
CORNER_BOUND = 0.08


def free_port() -> int:
    return free_udp_port()


class Sim(SimProcess):
    """`octopilot sim` on ephemeral loopback ports, sped up, on a perfect estimate unless the
    flags say ``--nav``."""

    def __init__(self, *flags: str) -> None:
        nav = "exact"
        if "--nav" in flags:
            i = flags.index("--nav")
            nav, flags = flags[i + 1], flags[:i] + flags[i + 2:]
        super().__init__(*flags, speedup=SPEEDUP, nav=nav)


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
    r = fly_path(door_path, chk, margin=None, connect=sim.url, log_path=log,
                 setpoint_rate=RATE)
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
    # every setpoint streamed was on the verified take-off column, path or landing column
    sp = np.stack([a["sp_x"], a["sp_y"], a["sp_z"]], axis=1)
    sp = sp[np.isfinite(sp).all(axis=1)]
    assert polyline_distance(sp, r.trajectory.verified_polyline).max() < 1e-3
    # the landed vehicle is below the goal
    last = np.array([a["x"][-1], a["y"][-1], a["z"][-1]])
    assert np.linalg.norm(last[:2] - np.array(GOAL[:2])) <= 0.2 and last[2] < 0.05


def test_feedforward_flight_holds_a_right_angle(sim_factory):
    chk = CollisionChecker(OccupancyMap.from_boxes([], resolution=0.1,
                                                   bounds=[-1, 5, -1, 5, 0, 3]), RADIUS)
    sim = sim_factory()
    r = fly_path(RIGHT_ANGLE, chk, margin=None, connect=sim.url, setpoint_rate=RATE,
                 speed=1.0)
    assert r.max_deviation <= CORNER_BOUND
    assert r.goal_error <= 0.05


class FakeAutopilot:
    """A PX4 stand-in on loopback UDP: HEARTBEATs, COMMAND_ACKs, and every
    SET_POSITION_TARGET_LOCAL_NED the client sends, decoded from the bytes received."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        self.client_port = free_port()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.setpoints: list = []
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.client_port))

    def _run(self) -> None:
        next_hb = 0.0
        while not self.stop.is_set():
            if time.monotonic() >= next_hb:
                self._send(self.mav.heartbeat_encode(2, 12, 1, 0, 3))  # quadrotor, PX4
                self._send(self.mav.local_position_ned_encode(0, 0, 0, 0, 0, 0, 0))
                next_hb = time.monotonic() + 0.1
            try:
                data, _ = self.sock.recvfrom(65535)
            except OSError:
                continue
            for msg in self.rx.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_LONG":
                    self._send(self.mav.command_ack_encode(msg.command, 0, 0, 0, 255, 191))
                elif msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    with self.lock:
                        self.setpoints.append(msg)

    def wait_setpoints(self, n: int, timeout: float = 5.0) -> list:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.setpoints) >= n:
                    return list(self.setpoints)
            time.sleep(0.01)
        raise AssertionError(f"only {len(self.setpoints)} setpoints in {timeout} s")

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.sock.close()


@pytest.fixture
def autopilot():
    ap = FakeAutopilot()
    yield ap
    ap.close()


def test_setpoints_on_the_wire_carry_the_velocity_feedforward(autopilot):
    with OffboardClient(f"udpin:127.0.0.1:{autopilot.client_port}", setpoint_rate=20.0,
                        heartbeat_timeout=3.0) as client:
        client.set_setpoint([1.0, 2.0, -3.0], 0.5, velocity=[0.4, -0.2, 0.1])
        client.start_stream()
        msgs = autopilot.wait_setpoints(3)
        m = msgs[-1]
        assert m.get_srcComponent() == 191 and (m.target_system, m.target_component) == (1, 1)
        assert m.coordinate_frame == 1  # MAV_FRAME_LOCAL_NED
        assert m.type_mask == TYPE_MASK_POSITION_VELOCITY_YAW == 2496
        # ignored: acceleration (bits 6-8) and yaw rate (11); used: x y z (0-2), vx vy vz
        # (3-5), yaw (10); FORCE (9) clear
        assert {b for b in range(16) if m.type_mask >> b & 1} == {6, 7, 8, 11}
        assert [m.x, m.y, m.z] == pytest.approx([1.0, 2.0, -3.0])
        assert [m.vx, m.vy, m.vz] == pytest.approx([0.4, -0.2, 0.1])
        assert m.yaw == pytest.approx(0.5)
        # position only: the PX4 position-and-yaw mask, velocity fields unused
        client.set_setpoint([1.0, 2.0, -3.0], 0.5)
        n = len(autopilot.wait_setpoints(1))
        m = autopilot.wait_setpoints(n + 1)[-1]
        assert m.type_mask == 2552 and [m.vx, m.vy, m.vz] == [0.0, 0.0, 0.0]
        # every new setpoint goes out when it is set, not only at the stream rate
        n = len(autopilot.wait_setpoints(1))
        for i in range(10):
            client.set_setpoint([10.0 + i, 0.0, -1.0], 0.0, velocity=[1.0, 0.0, 0.0])
        xs = {round(m.x) for m in autopilot.wait_setpoints(n + 10)[n:]}
        assert xs >= set(range(10, 20))


def test_a_setpoint_nobody_renews_is_streamed_without_its_feedforward(autopilot):
    """The caller busy (a long replan): after FEED_FORWARD_STALE the stream holds the last
    position instead of flying on through it at the feed-forward's speed; a new setpoint
    brings the feed-forward back."""
    from octopilot.flight.offboard import FEED_FORWARD_STALE

    with OffboardClient(f"udpin:127.0.0.1:{autopilot.client_port}", setpoint_rate=20.0,
                        heartbeat_timeout=3.0) as client:
        client.set_setpoint([1.0, 2.0, -3.0], 0.5, velocity=[1.0, 0.0, 0.0])
        client.start_stream()
        t0 = time.monotonic()
        n = len(autopilot.wait_setpoints(1))
        time.sleep(FEED_FORWARD_STALE + 0.25)
        msgs = autopilot.wait_setpoints(n + 1)
        late = msgs[-1]
        assert time.monotonic() - t0 > FEED_FORWARD_STALE
        assert late.type_mask == 2552 and [late.vx, late.vy, late.vz] == [0.0, 0.0, 0.0]
        assert [late.x, late.y, late.z] == pytest.approx([1.0, 2.0, -3.0])
        client.set_setpoint([1.1, 2.0, -3.0], 0.5, velocity=[1.0, 0.0, 0.0])
        m = autopilot.wait_setpoints(len(msgs) + 1)[-1]
        assert m.type_mask == 2496 and m.vx == pytest.approx(1.0)


def test_vehicle_killed_mid_flight(door_world, door_path, sim_factory):
    chk, _ = door_world
    sim = sim_factory()
    killed = {}

    def kill_once(follower, state):
        if "t" not in killed and follower.s > 2.0:
            sim.kill()
            killed["t"] = time.monotonic()

    with pytest.raises(FlightAbortedError, match="lost the vehicle") as err:
        fly_path(door_path, chk, margin=None, connect=sim.url, setpoint_rate=RATE,
                 on_step=kill_once)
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
        fly_path(door_path, chk, margin=None, client=client, on_step=stall_once)
    assert stalled.is_set()
    assert err.value.landed  # held, then landed with MAV_CMD_NAV_LAND


def _hold(lock, seconds):
    with lock:
        time.sleep(seconds)


def test_position_stream_lost_holds_then_lands(door_world, door_path, sim_factory):
    chk, _ = door_world
    # the estimator "fails" 4 s of sim time after arming, mid-path
    sim = sim_factory("--drop-position-after", "4")
    with pytest.raises(FlightAbortedError,
                       match=r"no LOCAL_POSITION_NED.*held, then landed") as err:
        fly_path(door_path, chk, margin=None, connect=sim.url, setpoint_rate=RATE)
    assert err.value.landed


def test_offboard_rejected(door_world, door_path, sim_factory, monkeypatch):
    chk, _ = door_world
    sim = sim_factory("--reject-offboard")
    # retried while "temporarily rejected" (PX4's estimate settling), here for 1.5 s, not 10
    monkeypatch.setattr(mission, "_OFFBOARD_WAIT", 1.5)
    with pytest.raises(CommandRejectedError,
                       match=r"MAV_CMD_DO_SET_MODE to OFFBOARD \(176\).*result 1 "
                             r"\(TEMPORARILY_REJECTED\).*waited [1-3] s"):
        fly_path(door_path, chk, margin=None, connect=sim.url, setpoint_rate=RATE)


def test_arming_rejected(door_world, door_path, sim_factory, monkeypatch):
    chk, _ = door_world
    sim = sim_factory("--reject-arm")
    monkeypatch.setattr(mission, "_OFFBOARD_WAIT", 1.5)
    with pytest.raises(CommandRejectedError,
                       match=r"MAV_CMD_COMPONENT_ARM_DISARM \(arm\) \(400\).*result 1 "
                             r"\(TEMPORARILY_REJECTED\).*waited [1-3] s.*preflight"):
        fly_path(door_path, chk, margin=None, connect=sim.url, setpoint_rate=RATE)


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
        fly_path(door_path, chk, margin=None, connect=url, heartbeat_timeout=0.5)


def test_unsafe_path_is_refused_before_connecting(door_world):
    chk, _ = door_world
    from octopilot.flight import FlightPlanError

    # through the wall; the connect string is never used
    with pytest.raises(FlightPlanError, match="not collision-free"):
        fly_path([[0, -1.5, 1.0], [4, -1.5, 1.0]], chk, connect="udpin:127.0.0.1:1")


def test_cli_fly_path_json(door_world, sim_factory, tmp_path, capsys):
    _, bt = door_world
    path_json = tmp_path / "path.json"
    # a 0.2 m vehicle: the 1 m door leaves it the 0.2 m tracking margin fly asks for
    assert main(["plan", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5",
                 "--planner", planner_name(), "--radius", "0.4",
                 "-o", str(path_json)]) == 0
    assert json.loads(path_json.read_text())["radius"] == 0.4
    sim = sim_factory()
    log = tmp_path / "f.csv"
    png = tmp_path / "flight.png"
    code = main(["fly", str(bt), "--path", str(path_json), "--radius", "0.15", "--connect",
                 sim.url,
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
        fly_path(door_path, chk, margin=None, connect=sim.url, setpoint_rate=RATE,
                 on_step=interrupt)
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


def _flight_line(out: str) -> dict[str, float]:
    line = next(t for t in out.splitlines() if t.startswith("flight:"))
    return {"deviation": float(line.split("max distance track to path ")[1].split()[0]),
            "clearance": float(line.split("min clearance of the track ")[1].split()[0]),
            "goal": float(line.split("landed ")[1].split()[0])}


def test_cli_fly_scenario_f_lands_on_the_pillar(sim_factory, tmp_path, capsys):
    # the test zone's scenario F ends 1 m above pillar 1: fly lands it on the pillar's top
    # (the map's, 3.06 m: the cells a 3 m box fills at 0.068 m), and a vehicle of the radius
    # the stated bound leaves (0.4 - 0.1 m) never touches anything on the way
    sc = SCENARIOS["F"]
    m = test_zone_map(bounds=sc.bounds)
    top = float(np.ceil(3.0 / m.resolution) * m.resolution)
    tz = m.save(tmp_path / "test_zone_f.npz")
    start = ",".join(f"{v:g}" for v in sc.start)
    sim = sim_factory("--map", str(tz), "--start", f"{sc.start[0]:g},{sc.start[1]:g},0",
                      "--vehicle-radius", f"{0.4 - TRACKING_ERROR_BOUND:g}")
    log = tmp_path / "f.csv"
    goal = ",".join(f"{v:g}" for v in sc.goal)
    # the pillar's top ends 0.12 m from the goal: with the default goal tolerance (0.15 m, the
    # landing error to expect of PX4) the vehicle might come down over its edge: refused
    code = main(["fly", str(tz), "--start", start, "--goal", goal, "--connect", sim.url])
    err = _one_error(capsys.readouterr().err)
    assert code == 2 and "the surface below the goal (z 3.06 m) ends within" in err, err
    # the sim's perfect estimate lands within centimetres: a tolerance that fits is flown
    code = main(["fly", str(tz), "--start", start, "--goal", goal, "--goal-tolerance", "0.08",
                 "--connect", sim.url, "--setpoint-rate", str(RATE), "--log", str(log)])
    out = capsys.readouterr().out
    assert code == 0, out
    got = _flight_line(out)
    assert got["deviation"] <= TRACKING_ERROR_BOUND and got["goal"] <= 0.05
    assert got["clearance"] >= 0.4 - TRACKING_ERROR_BOUND  # the airborne track, not the pillar
    assert "Collision" not in sim.stderr()
    a = read_flight_log(log)
    last = np.array([a["x"][-1], a["y"][-1], a["z"][-1]])
    assert a["armed"][-1] == 0 and a["landed_state"][-1] == 1
    assert last[2] == pytest.approx(top, abs=1e-3)  # standing on the pillar, not the floor
    assert np.linalg.norm(last[:2] - np.array(sc.goal[:2])) <= 0.1


def test_cli_fly_names_the_collision(door_world, sim_factory, capsys):
    # planned for radius 0.2 (and its margin) through the 1 m door; the simulated vehicle is
    # 0.6 m round: it hits the door's side, the sim disarms it and fly's error line says so
    _, bt = door_world
    sim = sim_factory("--map", str(bt), "--start", "0,-1.5,0", "--vehicle-radius", "0.6")
    code = main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--radius",
                 "0.2", "--connect", sim.url, "--setpoint-rate", str(RATE)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("octopilot: error: flight aborted: the vehicle disarmed in flight; "
                          "vehicle says: 'Collision at "), err
    assert "no landing commanded; it is on the ground" in err
    x, y, z = (float(v) for v in err.split("Collision at ")[1].split(":")[0].split(","))
    assert 0.8 < x < 1.5 and 0.5 < z < 2.0  # in front of the wall (x 1.5), in the air
    clearance = float(err.split("clearance ")[1].split()[0])
    assert clearance < 0.6
    assert "Collision at" in sim.stderr()


@pytest.mark.parametrize("argv,msg", [
    (["--start", "0,0,0"], "--start needs --map"),
    (["--vehicle-radius", "0.3", "--bounds", "0,1,0,1,0,1"], "--bounds, --vehicle-radius need"),
    (["--map", "MAP", "--vehicle-radius", "0"], "vehicle radius must be > 0"),
    (["--map", "MAP", "--start", "1.6,-1.5,1"], "lies in an occupied cell"),
    (["--map", "nope.npz"], "map file not found"),
])
def test_cli_sim_bad_map_input(door_world, argv, msg, capsys):
    _, bt = door_world
    argv = [str(bt) if a == "MAP" else a for a in argv]
    assert main(["sim", "--bind", "127.0.0.1:0", "--duration", "0.1", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("octopilot: error:") and msg in err, err


# -- navigation accuracy, ground truth and external vision (fast twins of test_px4_sitl) ------

def _one_error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("octopilot: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_cli_fly_gps_door_is_refused_before_arming(door_world, sim_factory, tmp_path, capsys):
    # the sim's GPS-grade estimate (calibrated on PX4 SIH): the 1 m door cannot be tracked
    _, bt = door_world
    sim = sim_factory("--map", str(bt), "--start", "0,-1.5,0", "--nav", "gps")
    log = tmp_path / "f.csv"
    code = main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--radius",
                 "0.2", "--connect", sim.url, "--truth", sim.truth_url, "--log", str(log)])
    cap = capsys.readouterr()
    assert code == 2, cap.out + cap.err
    err = _one_error(cap.err)
    assert "refusing to take off" in err and "expected tracking error" in err
    assert "gps" in err and "--vision" in err
    assert not log.exists() or not (read_flight_log(log)["armed"] == 1).any()


def test_cli_fly_vision_lands_on_the_truth(door_world, sim_factory, tmp_path, capsys):
    _, bt = door_world
    # a 0.15 m vehicle: the 1 m door leaves it the 0.31 m PX4 needs with vision at 1 m/s
    sim = sim_factory("--map", str(bt), "--start", "0,-1.5,0", "--nav", "vision",
                      "--vehicle-radius", "0.15")
    log = tmp_path / "f.csv"
    code = main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--radius",
                 "0.15", "--connect", sim.url, "--truth", sim.truth_url, "--vision",
                 sim.truth_url, "--setpoint-rate", str(RATE), "--log", str(log)])
    cap = capsys.readouterr()
    assert code == 0, cap.out + cap.err
    assert "vision navigation" in cap.out
    got = _flight_line(cap.out)
    assert "(true)" in cap.out
    assert got["clearance"] >= 0.15 and got["goal"] <= 0.2
    a = read_flight_log(log)
    up = a["armed"] == 1
    assert np.isfinite(a["true_x"][up]).all()
    true = np.stack([a["true_x"], a["true_y"], a["true_z"]], axis=1)[up]
    est = np.stack([a["x"], a["y"], a["z"]], axis=1)[up]
    assert np.linalg.norm(true - est, axis=1).max() < 0.15  # vision: centimetres
    assert "Collision" not in sim.stderr()


def test_cli_fly_vision_source_going_silent_lands(door_world, sim_factory, capsys):
    from conftest import UdpRelay

    _, bt = door_world
    # in real time: PX4's (and the sim's) own vision-loss failsafe runs on its clock
    sim = sim_factory("--map", str(bt), "--start", "0,-1.5,0", "--nav", "vision",
                      "--speedup", "1")
    vision_port, truth_port = free_port(), free_port()
    relay = UdpRelay(sim.truth_port, [vision_port, truth_port], cuttable={vision_port})

    def cut(follower, state):
        if follower.s > 2.0:
            relay.cut()

    try:
        chk = CollisionChecker(OccupancyMap.load(bt), 0.2)
        path = make_planner(planner_name(), CollisionChecker(chk.map, 0.4)).solve(
            START, GOAL).path
        with pytest.raises(FlightAbortedError, match=r"vision source .* went silent.*landed") \
                as err:
            fly_path(path, chk, margin=None, connect=sim.url,
                     vision=f"udpin:127.0.0.1:{vision_port}",
                     truth=f"udpin:127.0.0.1:{truth_port}", setpoint_rate=RATE, on_step=cut)
        assert err.value.landed
    finally:
        relay.close()


def test_cli_fly_vision_needs_px4_restarted_for_ekf2_hgt_ref(door_world, sim_factory, capsys):
    # the sim boots with PX4's GPS defaults: fly --vision sets EKF2 up and says to restart
    _, bt = door_world
    sim = sim_factory("--nav", "gps")
    code = main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--radius",
                 "0.2", "--connect", sim.url, "--vision", sim.truth_url])
    err = _one_error(capsys.readouterr().err)
    assert code == 2
    assert "EKF2_EV_CTRL 0 -> 15" in err and "EKF2_HGT_REF 1 -> 3" in err
    assert "restart it" in err


def test_cli_fly_no_estimate_without_the_vision_feed(door_world, sim_factory, capsys):
    _, bt = door_world
    sim = sim_factory("--nav", "vision")
    code = main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--radius",
                 "0.2", "--connect", sim.url, "--estimate-timeout", "2"])
    err = _one_error(capsys.readouterr().err)
    assert code == 2 and "no position estimate to fly on after 2 s" in err


@pytest.mark.parametrize("argv,msg", [
    (["--margin", "-1"], "--margin must be 'auto' or metres >= 0"),
    (["--margin", "abc"], "--margin must be 'auto' or metres >= 0"),
    (["--margin", "nan"], "--margin must be 'auto' or metres >= 0"),
    (["--goal-tolerance", "-0.1"], "--goal-tolerance must be metres > 0"),
    (["--dwell", "-1"], "--dwell must be seconds >= 0"),
    (["--vision", "nope"], "--vision 'nope': expected"),
    (["--truth", "udpin:127.0.0.1:0"], "port must be a number"),
    (["--truth", "CONNECT"], "is the --connect link"),
])
def test_cli_fly_bad_navigation_input(door_world, argv, msg, capsys):
    _, bt = door_world
    url = f"udpin:127.0.0.1:{free_port()}"
    argv = [url if a == "CONNECT" else a for a in argv]
    assert main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", *argv,
                 "--heartbeat-timeout", "0.2", "--connect", url]) == 2
    err = _one_error(capsys.readouterr().err)
    assert msg in err, err


def test_cli_fly_silent_vision_source_and_low_margin(door_world, sim_factory, capsys):
    _, bt = door_world
    sim = sim_factory("--nav", "exact")
    silent = f"udpin:127.0.0.1:{free_port()}"
    code = main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--radius",
                 "0.2", "--connect", sim.url, "--truth", silent])
    err = _one_error(capsys.readouterr().err)
    assert code == 2 and f"--truth {silent}: no pose" in err, err
    # a link that cannot be opened (an address this machine does not have)
    code = main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--radius",
                 "0.2", "--connect", sim.url, "--vision", "udpin:192.0.2.1:19410"])
    err = _one_error(capsys.readouterr().err)
    assert code == 2 and "cannot open --vision link 'udpin:192.0.2.1:19410'" in err, err
    # a margin below what the vehicle needs is refused before anything is planned
    code = main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--radius",
                 "0.2", "--connect", sim.url, "--margin", "0.05"])
    err = _one_error(capsys.readouterr().err)
    assert code == 2 and "--margin 0.05 m is below the expected tracking error" in err, err
