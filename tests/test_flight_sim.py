"""The simulated vehicle keeps PX4's rules. Real MAVLink 2 over loopback UDP, with sim time
stepped by the test (``advance_to``) so every timing rule is checked deterministically. With a
map it stands on obstacles' tops and crashes into their sides."""

from __future__ import annotations

import math
import select
import socket
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

mavlink2 = pytest.importorskip("pymavlink.dialects.v20.common")

from octopilot.collision import clearance_naive  # noqa: E402
from octopilot.errors import InputError  # noqa: E402
from octopilot.flight._model import (  # noqa: E402
    MulticopterModel,
    MulticopterParams,
    airborne,
    contact_nb,
    in_collision,
    support_height_nb,
    support_height_py,
    support_heights,
)
from octopilot.flight.frames import (  # noqa: E402
    HOLD_MODE,
    LAND_MODE,
    OFFBOARD_MODE,
    TYPE_MASK_POSITION_YAW,
)
from octopilot.flight.offboard import TYPE_MASK_POSITION_VELOCITY_YAW  # noqa: E402
from octopilot.flight.sim import SimConfig, SimVehicle, SimWorld  # noqa: E402
from octopilot.occupancy import OccupancyMap  # noqa: E402

ACC_IGNORE, FORCE, YAW_RATE_IGNORE = 64 | 128 | 256, 512, 2048  # POSITION_TARGET_TYPEMASK
POSITION_IGNORE = 1 | 2 | 4


class Link:
    """A ground station socket talking to one SimVehicle (which the test steps by hand)."""

    def __init__(self, world=None, **cfg):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.reports = []
        # the controller's tests fly on a perfect estimate unless they say otherwise
        cfg.setdefault("nav", "exact")
        cfg.setdefault("truth_target", None)
        self.sim = SimVehicle(SimConfig(bind=("127.0.0.1", 0), target=self.sock.getsockname(),
                                        **cfg), world=world, report=self.reports.append)
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=191)
        self.rx = mavlink2.MAVLink(None)
        self.inbox = []
        self.magics = set()

    def close(self):
        self.sim.close()
        self.sock.close()

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.sim.address)
        self.sim._receive(0.5)

    def drain(self):
        while select.select([self.sock], [], [], 0.05)[0]:
            data, _ = self.sock.recvfrom(65535)
            self.magics.add(data[0])
            self.inbox.extend(self.rx.parse_buffer(data) or [])
        out, self.inbox = self.inbox, []
        return out

    def command(self, cmd, *params):
        p = list(params) + [0.0] * (7 - len(params))
        self.drain()
        self.send(self.mav.command_long_encode(1, 1, cmd, 0, *p))
        acks = [m for m in self.drain() if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == cmd
        return acks[0].result

    def setpoint(self, n=0.0, e=0.0, d=0.0, *, mask=TYPE_MASK_POSITION_YAW, vel=(0, 0, 0),
                 acc=(0, 0, 0)):
        self.send(self.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, mask, n, e, d, *vel, *acc, 0.0, 0))

    def stream(self, seconds, rate=10.0, **sp):
        """Setpoints at ``rate`` for ``seconds`` of sim time."""
        t_end = self.sim.t + seconds
        while self.sim.t < t_end - 1e-9:
            self.setpoint(**sp)
            self.sim.advance_to(self.sim.t + 1.0 / rate)

    def last(self, kind):
        msgs = [m for m in self.drain() if m.get_type() == kind]
        return msgs[-1] if msgs else None

    def heartbeat(self):
        self.sim.advance_to(self.sim.t + 1.01)  # one heartbeat period
        return self.last("HEARTBEAT")


@pytest.fixture
def link():
    lk = Link()
    yield lk
    lk.close()


def offboard_armed(link):
    link.stream(1.2)
    assert link.command(176, 1, 6, 0) == 0
    assert link.command(400, 1) == 0


def test_heartbeat_like_px4(link):
    link.sim.advance_to(0.1)
    msgs = link.drain()
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.autopilot == 12 and hb.type == 2  # PX4, quadrotor
    assert hb.base_mode & 1 and not hb.base_mode & 128  # custom mode, disarmed
    assert hb.custom_mode == HOLD_MODE
    assert link.magics == {0xFD}  # every packet is MAVLink 2
    ess = next(m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE")
    assert ess.landed_state == 1  # on ground
    assert any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)


def test_offboard_needs_more_than_one_second_of_stream(link):
    assert link.command(176, 1, 6, 0) == 1  # no stream: temporarily rejected
    link.stream(0.8)
    assert link.command(176, 1, 6, 0) == 1  # 0.8 s of stream is not enough
    link.stream(0.4)
    assert link.command(176, 1, 6, 0) == 0
    link.setpoint()
    assert link.heartbeat().custom_mode == OFFBOARD_MODE == 393216


def test_offboard_needs_a_stream_faster_than_2_hz(link):
    link.stream(3.0, rate=1.5)
    assert link.command(176, 1, 6, 0) == 1


def test_arming_in_offboard_needs_the_stream(link):
    link.stream(1.2)
    assert link.command(176, 1, 6, 0) == 0
    link.sim.advance_to(link.sim.t + 0.6)  # stream stopped 0.6 s ago: slower than 2 Hz
    assert link.command(400, 1) == 1
    link.stream(0.3)
    assert link.command(400, 1) == 0
    link.setpoint()
    assert link.heartbeat().base_mode & 128


def test_setpoint_loss_leaves_offboard_after_com_of_loss_t(link):
    offboard_armed(link)
    link.stream(3.0, d=-1.0)  # climb to 1 m
    t_stop = link.sim.t
    link.sim.advance_to(t_stop + 0.9)
    assert link.sim.custom_mode == OFFBOARD_MODE
    link.sim.advance_to(t_stop + 1.1)
    assert link.sim.custom_mode == HOLD_MODE
    texts = [m.text for m in link.drain() if m.get_type() == "STATUSTEXT"]
    assert any("offboard" in t.lower() for t in texts)
    link.sim.advance_to(link.sim.t + 2.0)  # Hold keeps it in the air where it was
    assert link.sim.model.pos[2] == pytest.approx(-1.0, abs=0.15)


def test_land_and_auto_disarm(link):
    offboard_armed(link)
    link.stream(4.0, d=-1.0)
    assert link.sim.model.pos[2] == pytest.approx(-1.0, abs=0.1)
    assert link.command(21, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan")) == 0
    assert link.sim.custom_mode == LAND_MODE
    link.sim.advance_to(link.sim.t + 0.5)
    assert link.last("EXTENDED_SYS_STATE").landed_state == 4  # landing
    while not link.sim.landed:
        link.sim.advance_to(link.sim.t + 0.05)
        assert link.sim.t < 60
    touchdown = link.sim.t
    assert link.sim.armed
    link.sim.advance_to(touchdown + 1.8)
    assert link.sim.armed  # COM_DISARM_LAND = 2 s
    link.sim.advance_to(touchdown + 2.1)
    assert not link.sim.armed
    assert link.last("EXTENDED_SYS_STATE").landed_state == 1


def test_disarm_in_air_needs_force(link):
    offboard_armed(link)
    link.stream(3.0, d=-1.0)
    assert link.command(400, 0) == 1
    assert link.command(400, 0, 21196) == 0
    assert not link.sim.armed


def test_preflight_auto_disarm(link):
    link.stream(1.2)
    assert link.command(400, 1) == 0  # armed in Hold, never takes off
    link.sim.advance_to(link.sim.t + 9.5)
    assert link.sim.armed
    link.sim.advance_to(link.sim.t + 0.6)  # COM_DISARM_PRFLT = 10 s
    assert not link.sim.armed


def test_unsupported_command_and_modes(link):
    assert link.command(22) == 3  # NAV_TAKEOFF is not modelled: UNSUPPORTED
    assert link.command(176, 1, 3, 0) == 1  # Position mode needs RC
    assert link.command(176, 0, 6, 0) == 2  # no custom-mode flag


def test_set_message_interval(link):
    assert link.command(511, 32, 1e6 / 50) == 0  # LOCAL_POSITION_NED at 50 Hz
    link.drain()
    link.sim.advance_to(link.sim.t + 1.0)
    n = sum(m.get_type() == "LOCAL_POSITION_NED" for m in link.drain())
    assert 48 <= n <= 52


def test_param_values_are_bit_packed(link):
    link.drain()
    link.send(link.mav.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1))
    pv = link.last("PARAM_VALUE")
    assert pv.param_type == 6  # INT32, bytes copied into the float
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0
    link.send(link.mav.param_request_read_encode(1, 1, b"MAV_SYS_ID", -1))
    pv = link.last("PARAM_VALUE")
    assert pv.param_value != 1.0
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 1
    link.send(link.mav.param_request_read_encode(1, 1, b"MPC_XY_P", -1))
    assert link.last("PARAM_VALUE").param_value == pytest.approx(0.95)


@pytest.mark.parametrize("cfg,cmd", [({"reject_offboard": True}, (176, 1, 6, 0)),
                                     ({"reject_arm": True}, (400, 1))])
def test_fault_injection(cfg, cmd):
    lk = Link(**cfg)
    try:
        lk.stream(1.2)
        assert lk.command(*cmd) == 1
    finally:
        lk.close()


def test_garbage_on_the_port_is_ignored(link):
    link.sock.sendto(b"\xfd\x09garbage that is not mavlink", link.sim.address)
    link.sim._receive(0.2)
    assert link.command(511, 32, 1e6 / 20) == 0


def climb_to_one_metre(link):
    offboard_armed(link)
    link.stream(5.0, d=-1.0)
    assert link.sim.model.pos[2] == pytest.approx(-1.0, abs=0.05)


def fly_north(link, speed, seconds, *, feedforward):
    """Setpoints moving north at ``speed`` from the vehicle's position, 20 Hz of sim time;
    returns the last setpoint's north."""
    n0, t0 = float(link.sim.model.pos[0]), link.sim.t
    n = n0
    while link.sim.t < t0 + seconds:
        n = n0 + speed * (link.sim.t - t0)
        if feedforward:
            link.setpoint(n, 0.0, -1.0, mask=TYPE_MASK_POSITION_VELOCITY_YAW, vel=(speed, 0, 0))
        else:
            link.setpoint(n, 0.0, -1.0)
        link.sim.advance_to(link.sim.t + 0.05)
    return n


def test_velocity_feedforward_removes_the_position_lag(link):
    climb_to_one_metre(link)
    n = fly_north(link, 1.0, 8.0, feedforward=True)
    # vel_sp = vel_ff + MPC_XY_P * (pos_sp - pos): on the setpoint, at its speed
    assert link.sim.model.pos[0] == pytest.approx(n, abs=0.06)
    assert link.sim.model.vel[0] == pytest.approx(1.0, abs=0.02)


def test_position_only_setpoints_trail_by_v_over_mpc_xy_p(link):
    climb_to_one_metre(link)
    n = fly_north(link, 1.0, 8.0, feedforward=False)
    lag = n - link.sim.model.pos[0]
    assert lag == pytest.approx(1.0 / link.sim.model.params.xy_p, abs=0.1)


def test_velocity_only_setpoints_are_flown(link):
    # PX4 takes velocity setpoints (position ignored) in Offboard: they count as a stream too
    mask = POSITION_IGNORE | ACC_IGNORE | YAW_RATE_IGNORE
    for _ in range(13):
        link.setpoint(mask=mask, vel=(0, 0, -0.5))
        link.sim.advance_to(link.sim.t + 0.1)
    assert link.command(176, 1, 6, 0) == 0
    assert link.command(400, 1) == 0
    for _ in range(40):
        link.setpoint(mask=mask, vel=(0.5, 0, -0.5))
        link.sim.advance_to(link.sim.t + 0.1)
    assert link.sim.model.vel.tolist() == pytest.approx([0.5, 0, -0.5], abs=0.02)


@pytest.mark.parametrize("mask", [
    # an acceleration flagged as force: "SET_POSITION_TARGET_LOCAL_NED force not supported"
    TYPE_MASK_POSITION_YAW & ~ACC_IGNORE | FORCE,
    # nothing left to control: "SET_POSITION_TARGET_LOCAL_NED invalid"
    0b111111111 | YAW_RATE_IGNORE,
])
def test_setpoints_px4_drops_are_no_stream(link, mask):
    for _ in range(13):
        link.setpoint(mask=mask)
        link.sim.advance_to(link.sim.t + 0.1)
    assert link.command(176, 1, 6, 0) == 1  # no offboard signal: OFFBOARD refused
    assert link.sim.setpoint is None


def test_unpaired_horizontal_setpoint_stops_the_vehicle(link):
    climb_to_one_metre(link)
    fly_north(link, 1.0, 4.0, feedforward=True)
    assert link.sim.model.vel[0] > 0.9
    # x set, y ignored: PX4's receiver takes it, PositionControl::_inputValid refuses it and
    # the failsafe setpoint stops the vehicle where it is ("Failsafe: stop and wait")
    for _ in range(40):
        link.setpoint(5.0, 0.0, -1.0, mask=TYPE_MASK_POSITION_YAW | 2)
        link.sim.advance_to(link.sim.t + 0.1)
    assert not link.sim.model.setpoint_valid
    assert link.sim.custom_mode == OFFBOARD_MODE
    assert np.linalg.norm(link.sim.model.vel) < 0.02


def test_model_gives_the_position_term_priority_over_the_feedforward():
    # ControlMath::constrainXY: the P term keeps its share of MPC_XY_VEL_MAX first
    m = MulticopterModel(MulticopterParams(xy_vel_max=2.0))
    nan = math.nan
    vsp = m.velocity_setpoint(np.array([1.0, 0.0, 0.0]), np.array([0.0, 3.0, nan]))
    assert vsp[0] == pytest.approx(0.95)  # MPC_XY_P * 1 m, untouched
    assert np.hypot(vsp[0], vsp[1]) == pytest.approx(2.0) and vsp[2] == 0.0
    vsp = m.velocity_setpoint(np.array([4.0, 0.0, 0.0]), np.array([0.0, 3.0, 0.0]))
    assert vsp.tolist() == pytest.approx([2.0, 0.0, 0.0])  # P alone beyond the limit
    # NaN position: the velocity setpoint alone; NaN velocity: the P term alone
    vsp = m.velocity_setpoint(np.array([nan, nan, -1.0]), np.array([0.3, -0.4, nan]))
    assert vsp.tolist() == pytest.approx([0.3, -0.4, -1.0])


# -- a map: support surfaces and collisions ---------------------------------------------------

RES = 0.1
BOX = (1.0, 2.0, -0.5, 0.5, 0.0, 1.0)  # its top, 1.0, lies on a cell face
WALL = (1.5, 1.7, -3.0, 3.0, 0.0, 3.0)
BOUNDS = [-1, 4, -3, 3, 0, 3]


def world_link(boxes, radius=0.3, start=None):
    m = OccupancyMap.from_boxes(boxes, resolution=RES, bounds=BOUNDS)
    return Link(world=SimWorld(m, radius, start=start))


def texts(msgs):
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def fly_to(link, n, e, d, seconds, rate=20.0):
    """Position setpoints at (n, e, d) for ``seconds`` of sim time; every message received."""
    link.stream(seconds, rate, n=n, e=e, d=d)
    return link.drain()


def test_lands_and_stands_on_top_of_a_box():
    link = world_link([BOX])
    try:
        offboard_armed(link)
        got = fly_to(link, 0.0, 0.0, -1.6, 5.0)  # up to 1.6 m: 0.6 m over the box top
        got += fly_to(link, 0.0, 1.5, -1.6, 8.0)  # over the box (world x = east = 1.5)
        assert link.sim.model.pos.tolist() == pytest.approx([0.0, 1.5, -1.6], abs=0.03)
        assert link.command(21, 0, 0, 0, *[float("nan")] * 4) == 0
        while not link.sim.landed:
            link.sim.advance_to(link.sim.t + 0.05)
            assert link.sim.t < 60
        got += link.drain()
        # it stopped on the box's top, 1 m above where it started, not on the ground
        link.sim.advance_to(link.sim.t + 0.1)
        pos = link.last("LOCAL_POSITION_NED")
        assert pos.z == pytest.approx(-1.0, abs=1e-6)
        assert (pos.x, pos.y) == pytest.approx((0.0, 1.5), abs=0.05)
        link.sim.advance_to(link.sim.t + 2.1)  # COM_DISARM_LAND: disarms standing there
        later = link.drain()
        got += later
        assert not link.sim.armed
        assert [m.landed_state for m in later if m.get_type() == "EXTENDED_SYS_STATE"][-1] == 1
        assert link.sim.model.pos[2] == pytest.approx(-1.0, abs=1e-6)
        # resting on the top (the ball is in it) is contact from below, never a collision
        assert link.sim.collision is None and link.reports == []
        assert not [t for t in texts(got) if "Collision" in t]
        assert "Disarmed by auto disarm on land" in texts(got)
    finally:
        link.close()


def test_takes_off_from_a_box_top_it_started_on():
    link = world_link([BOX], start=(1.5, 0.0, 2.0))  # dropped onto the top
    try:
        assert link.sim.world.start.tolist() == pytest.approx([1.5, 0.0, 1.0])
        offboard_armed(link)
        fly_to(link, 0.0, 0.0, -1.0, 5.0)  # 1 m above the box top
        assert link.sim.world.to_world(link.sim.model.pos)[2] == pytest.approx(2.0, abs=0.03)
        assert link.sim.collision is None and not link.sim.landed
        fly_to(link, 0.0, 2.0, -1.0, 6.0)  # off the edge: the floor is the ground again
        assert link.sim.model.floor == pytest.approx(1.0)  # NED: 1 m below the start
    finally:
        link.close()


def test_flying_through_a_wall_is_a_crash():
    # setpoints straight through a wall (no planner, no verification): the sim must catch it
    link = world_link([WALL], radius=0.3)
    try:
        offboard_armed(link)
        fly_to(link, 0.0, 0.0, -1.0, 5.0)
        for k in range(100):  # east at 1 m/s with feed-forward, to 5 m past the start
            link.setpoint(0.0, 0.05 * k, -1.0, mask=TYPE_MASK_POSITION_VELOCITY_YAW,
                          vel=(0.0, 1.0, 0.0))
            link.sim.advance_to(link.sim.t + 0.05)
        got = link.drain()
        crash = [t for t in texts(got) if t.startswith("Collision at ")]
        assert len(crash) == 1, texts(got)
        # the ball (radius 0.3) touched the wall's face x = 1.5 at about x 1.2, at 1 m
        x, y, z = (float(v) for v in crash[0][len("Collision at "):].split(":")[0].split(","))
        assert x == pytest.approx(1.2, abs=0.02) and y == pytest.approx(0.0, abs=0.02)
        assert z == pytest.approx(1.0, abs=0.05)
        clearance = float(crash[0].split("clearance ")[1].split()[0])
        assert 0.28 < clearance < 0.3
        assert "Disarmed by collision" in texts(got)
        c = link.sim.collision
        assert c is not None and c.clearance < 0.3 and c.position[0] == pytest.approx(x, abs=0.01)
        assert link.reports and "Collision at" in link.reports[0]
        hb = [m for m in got if m.get_type() == "HEARTBEAT"]
        assert not hb[-1].base_mode & 128  # disarmed
        # it fell where it hit and lies on the ground in front of the wall, not beyond it
        link.sim.advance_to(link.sim.t + 3.0)
        pos = link.last("LOCAL_POSITION_NED")
        assert pos.z == pytest.approx(0.0, abs=1e-6) and pos.y < 1.25
        assert link.sim.landed and np.linalg.norm(link.sim.model.vel) < 1e-9
    finally:
        link.close()


def test_descending_beside_a_ledge_is_a_crash():
    # the centre clears the box's side by 0.2 m: landing there the ball hits the top edge
    link = world_link([BOX], radius=0.3)
    try:
        offboard_armed(link)
        fly_to(link, 0.0, 0.0, -1.6, 5.0)
        fly_to(link, 0.0, 0.8, -1.6, 5.0)
        assert link.command(21, 0, 0, 0, *[float("nan")] * 4) == 0
        link.sim.advance_to(link.sim.t + 5.0)
        got = link.drain()
        assert any(t.startswith("Collision at ") for t in texts(got))
        # the centre is 0.2 m from the edge (x 1, z 1): the ball reaches it sqrt(0.3^2 - 0.2^2) up
        assert link.sim.collision.position[2] == pytest.approx(1.0 + math.sqrt(0.05), abs=0.02)
    finally:
        link.close()


def test_world_start_is_checked_and_dropped_onto_the_surface():
    m = OccupancyMap.from_boxes([BOX], resolution=RES, bounds=BOUNDS)
    assert SimWorld(m).start.tolist() == [0.0, 0.0, 0.0]  # the ground at the world origin
    assert SimWorld(m, start=(1.5, 0.0, 2.5)).start.tolist() == pytest.approx([1.5, 0, 1.0])
    assert SimWorld(m, start=(1.5, 0.0, 1.0)).start.tolist() == pytest.approx([1.5, 0, 1.0])
    with pytest.raises(InputError, match="lies in an occupied cell"):
        SimWorld(m, start=(1.5, 0.0, 0.5))
    with pytest.raises(InputError, match="vehicle radius must be > 0"):
        SimWorld(m, radius=0.0)


def test_collision_rule():
    r = 0.4
    # standing (h = 0) or landing with the surface below the nearest thing: not a collision
    assert not in_collision(0.0, 0.0, r) and not in_collision(0.25, 0.25, r)
    # something nearer than the surface below, or contact high up: a collision
    assert in_collision(0.25, 0.1, r) and in_collision(2.0, 0.39, r)
    assert not in_collision(2.0, 0.4, r)
    assert airborne(2.0, 0.39, r) and not airborne(0.25, 0.25, r) and airborne(0.25, 0.1, r)


@st.composite
def random_maps(draw):
    shape = draw(st.tuples(st.integers(1, 6), st.integers(1, 6), st.integers(1, 8)))
    bits = draw(st.lists(st.booleans(), min_size=int(np.prod(shape)),
                         max_size=int(np.prod(shape))))
    origin = draw(st.tuples(*[st.integers(-5, 5)] * 3))
    return OccupancyMap.from_array(np.array(bits).reshape(shape), resolution=RES,
                                   origin=np.array(origin) * RES)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(m=random_maps(), seed=st.integers(0, 2**31), ground=st.sampled_from([0.0, -0.3]))
def test_support_kernel_equals_its_twin(m, seed, ground):
    rng = np.random.default_rng(seed)
    lo, hi = m.origin - 0.3, m.origin + np.array(m.shape) * RES + 0.3
    pts = rng.uniform(lo, hi, size=(40, 3))
    # and points exactly on cell top faces, where standing vehicles are
    pts[:10, 2] = m.origin[2] + RES * rng.integers(0, m.shape[2] + 1, size=10)
    fast = support_heights(m, pts, ground)
    slow = [support_height_py(m, *p, ground) for p in pts]
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-12)
    assert np.all((fast <= pts[:, 2] + 1e-6) | (fast == ground))  # below, or the plane
    args = (m.blocked, np.ascontiguousarray(m.origin), RES)
    assert support_height_nb(*args, *pts[0], ground) == fast[0]


def test_contact_kernel_is_the_exact_clearance_on_the_padded_map():
    m = OccupancyMap.from_boxes([BOX, WALL], resolution=RES, bounds=BOUNDS)
    w = SimWorld(m, radius=0.5)
    rng = np.random.default_rng(3)
    pts = rng.uniform([-1.5, -3.5, -0.5], [4.5, 3.5, 3.5], size=(300, 3))
    exact = clearance_naive(m, pts)
    for p, d in zip(pts, exact, strict=True):
        s, c = contact_nb(w.checker.geom, *p, w.ground, 0.5)
        assert s == pytest.approx(support_height_py(m, *p, w.ground), abs=1e-12)
        if d < 0.5:  # exact below the radius, off the original grid too
            assert c == pytest.approx(d, abs=1e-9)
        else:
            assert c >= 0.5 - 1e-9


# -- the estimate it flies on, the truth it sends ------------------------------------------------

def _truth_socket():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _recv_all(sock, rx, kind):
    out = []
    while select.select([sock], [], [], 0.05)[0]:
        data, _ = sock.recvfrom(65535)
        out += [m for m in rx.parse_buffer(data) or [] if m.get_type() == kind]
    return out


def test_gps_nav_flies_a_wandering_estimate_and_says_how_good_it_is():
    pymap3d = pytest.importorskip("pymap3d")
    from octopilot.flight.sim import SIH_REFERENCE

    truth = _truth_socket()
    lk = Link(nav="gps", nav_seed=1, truth_target=truth.getsockname())
    rx = mavlink2.MAVLink(None)
    try:
        lk.drain()
        lk.sim.advance_to(lk.sim.t + 3.0)
        msgs = lk.drain()
        est = [m for m in msgs if m.get_type() == "ESTIMATOR_STATUS"][-1]
        gps = [m for m in msgs if m.get_type() == "GPS_RAW_INT"][-1]
        pos = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
        assert (est.pos_horiz_accuracy, est.pos_vert_accuracy) == pytest.approx((0.29, 0.30))
        assert est.flags & (8 | 16 | 32) == 8 | 16 | 32
        assert (gps.fix_type, gps.h_acc, gps.v_acc, gps.eph) == (3, 900, 1780, 70)
        # the estimate is off the truth (the vehicle stands at its origin) by the model's error
        off = np.array([pos.x, pos.y, pos.z])
        assert off == pytest.approx(lk.sim.offset, abs=0.05)
        assert 0.02 < np.linalg.norm(off) < 2.0
        # the truth goes out as SIH's does: geodetic about SIH's boot point, 25 Hz
        hil = _recv_all(truth, rx, "HIL_STATE_QUATERNION")
        assert 70 <= len(hil) <= 80
        lat, lon, alt = hil[-1].lat * 1e-7, hil[-1].lon * 1e-7, hil[-1].alt * 1e-3
        ned = pymap3d.geodetic2ned(lat, lon, alt, *SIH_REFERENCE)
        assert np.array(ned, dtype=float) == pytest.approx(lk.sim.model.pos, abs=0.02)
        # hovering at 1 m it holds its *estimate* there: the truth is off by the error
        offboard_armed(lk)
        lk.stream(8.0, d=-1.0)
        est = lk.last("LOCAL_POSITION_NED")
        assert [est.x, est.y, est.z] == pytest.approx([0, 0, -1.0], abs=0.2)
        assert np.linalg.norm(lk.sim.offset) > 0.02
    finally:
        lk.close()
        truth.close()


def test_vision_nav_needs_the_feed():
    lk = Link(nav="vision")
    try:
        lk.drain()
        lk.sim.advance_to(lk.sim.t + 2.0)
        msgs = lk.drain()
        assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
        est = [m for m in msgs if m.get_type() == "ESTIMATOR_STATUS"][-1]
        assert not est.flags & 8
        lk.stream(1.2)
        assert lk.command(400, 1) == 1  # arming refused without a position

        def feed(seconds, n=0.0, e=0.0, d=0.0, v=(0.0, 0.0, 0.0)):
            t_end = lk.sim.t + seconds
            while lk.sim.t < t_end:
                lk.send(lk.mav.odometry_encode(0, 20, 12, n, e, d, [1, 0, 0, 0], *v, 0,
                                               0, 0, [float("nan")] * 21,
                                               [float("nan")] * 21, 0, 2, 100))
                lk.setpoint(d=-1.0)
                lk.sim.advance_to(lk.sim.t + 0.02)

        feed(1.0, n=0.5)  # the vision frame says 0.5 m north of where the sim stands
        pos = lk.last("LOCAL_POSITION_NED")
        assert pos is not None and pos.x == pytest.approx(0.5, abs=0.1)
        assert lk.command(176, 1, 6, 0) == 0 and lk.command(400, 1) == 0
        # fed its own truth it flies on it; the feed stops in the air: it descends
        for _ in range(150):
            feed(0.02, *lk.sim.model.pos, v=tuple(lk.sim.model.vel))
        assert lk.sim.model.pos[2] < -0.5
        lk.stream(1.5, d=-1.0)
        lk.drain()
        lk.sim.advance_to(lk.sim.t + 1.0)
        # no position: no LOCAL_POSITION_NED any more, and PX4's descend failsafe
        assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in lk.drain())
        assert not lk.sim._position_valid and lk.sim.custom_mode == LAND_MODE
    finally:
        lk.close()


def test_param_set_is_read_back(link):
    link.drain()
    link.send(link.mav.param_set_encode(1, 1, b"EKF2_EV_CTRL",
                                        struct.unpack("<f", struct.pack("<i", 15))[0], 6))
    pv = link.last("PARAM_VALUE")
    assert pv.param_id == "EKF2_EV_CTRL"
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 15
