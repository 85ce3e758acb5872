"""The rerun live view: ``plan`` and ``fly`` (against ``octopilot sim``) write ``.rrd`` files
that rerun's own reader opens, with the map, the plan, the vehicle, its track and the
setpoints; a viewer address nothing answers on is one error line."""

from __future__ import annotations

import socket

import pytest

rr = pytest.importorskip("rerun", reason="the viz extra (rerun-sdk) is not installed")
pytest.importorskip("pymavlink")

from octopilot.cli import main  # noqa: E402
from octopilot.flight.log import read_flight_log  # noqa: E402
from octopilot.liveview import entity_paths  # noqa: E402
from test_flight_offboard import RATE, Sim  # noqa: E402


def test_plan_saves_the_map_and_the_path(door_bt, tmp_path, capsys):
    rrd = tmp_path / "plan.rrd"
    code = main(["plan", str(door_bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5",
                 "--radius", "0.3", "--rerun-save", str(rrd)])
    assert code == 0, capsys.readouterr().err
    assert {"/world/map", "/world/plan"} <= entity_paths(rrd)


def test_fly_streams_vehicle_track_and_setpoints(door_bt, tmp_path, capsys):
    rrd, log = tmp_path / "fly.rrd", tmp_path / "fly.csv"
    with Sim("--map", str(door_bt), "--start", "0,-1.5,0", "--vehicle-radius", "0.2") as sim:
        code = main(["fly", str(door_bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5",
                     "--radius", "0.2", "--connect", sim.url, "--setpoint-rate", str(RATE),
                     "--log", str(log), "--rerun-save", str(rrd)])
    assert code == 0, capsys.readouterr().err
    got = entity_paths(rrd)
    assert {"/world/map", "/world/plan", "/world/vehicle", "/world/track",
            "/world/setpoint"} <= got, got
    rows = len(read_flight_log(log)["t"])
    assert rows > 50


def test_a_viewer_that_is_not_there_is_one_line(door_bt, capsys):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = main(["plan", str(door_bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5",
                 "--rerun-connect", f"127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith(f"octopilot: error: --rerun-connect 127.0.0.1:{port}: no rerun "
                             "viewer there"), err



def test_a_failing_listener_is_dropped_and_the_log_goes_on(tmp_path):
    from octopilot.flight.log import COLUMNS, FlightLog

    seen: list[dict] = []

    def broken(row):
        raise RuntimeError("viewer gone")

    log = FlightLog(tmp_path / "f.csv", listeners=[broken, seen.append])
    for i in range(3):
        log.record(time_boot_ms=i, phase="cruise", custom_mode=0, armed=True, landed_state=2,
                   world=[i, 0, 1], world_vel=[1, 0, 0], ned=[0, i, -1],
                   setpoint=[i, 0, 1], t=log.t0 + i)
    log.close()
    assert [r["x"] for r in seen] == [0.0, 1.0, 2.0] and tuple(seen[0]) == COLUMNS
    assert log.listener_errors == ["RuntimeError: viewer gone"]
    assert len(read_flight_log(tmp_path / "f.csv")["t"]) == 3


def test_the_built_map_and_each_plan_stay_on_the_timeline(tmp_path):
    """What explore sends: the map as it grows (meshed on the view's own thread) and every
    plan, each at its time; the truth translucent and static."""
    from rerun.chunk import RrdReader

    from octopilot.liveview import LiveView
    from octopilot.occupancy import OccupancyMap

    rrd = tmp_path / "explore.rrd"
    lv = LiveView(save=rrd)
    truth = OccupancyMap.from_boxes([(2, 3, -1, 1, 0, 2), (5, 6, -1, 1, 0, 2)],
                                    resolution=0.1, bounds=[0, 8, -2, 2, 0, 2])
    lv.map(truth, translucent=True)
    seen = OccupancyMap.from_boxes([(2, 3, -1, 1, 0, 2)], resolution=0.1,
                                   bounds=[0, 8, -2, 2, 0, 2])
    for t in (1.0, 3.0):
        lv.built(seen if t < 2 else truth, t)
        lv.plan([[0, 0, 1], [4, 1.5, 1], [8, 0, 1]], radius=0.4, t=t)
    lv.close()
    rows: dict[str, list] = {}
    for ch in RrdReader(str(rrd)).store().stream():
        rows.setdefault(str(ch.entity_path), []).append(ch)
    assert sum(c.num_rows for c in rows["/world/built"]) == 2
    assert sum(c.num_rows for c in rows["/world/plan"]) == 2
    assert all(not c.is_static for c in rows["/world/built"] + rows["/world/plan"])
    assert all(c.is_static for c in rows["/world/map"])
