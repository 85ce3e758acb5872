"""ENU/NED conversion, PX4 custom_mode encoding and PARAM_VALUE bit-packing, against the
numbers of PX4 and MAVLink."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from octopilot.errors import InputError
from octopilot.flight.frames import (
    HOLD_MODE,
    LAND_MODE,
    MAV_FRAME_LOCAL_NED,
    OFFBOARD_MODE,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    TYPE_MASK_POSITION_YAW,
    decode_custom_mode,
    enu_to_ned,
    mode_name,
    ned_to_enu,
    px4_custom_mode,
    yaw_enu_to_ned,
)
from octopilot.flight.offboard import decode_param_value


def test_enu_to_ned_axes():
    # n = y, e = x, d = -z
    assert enu_to_ned([[1.0, 2.0, 3.0]]).tolist() == [[2.0, 1.0, -3.0]]
    assert enu_to_ned([[0.0, 0.0, 1.5]]).tolist() == [[0.0, 0.0, -1.5]]  # 1.5 m up = d -1.5


def test_enu_to_ned_relative_to_origin():
    origin = [4.0, -1.0, 0.5]
    ned = enu_to_ned([[5.0, 1.0, 2.5]], origin)
    assert ned.tolist() == [[2.0, 1.0, -2.0]]
    assert ned_to_enu(ned, origin).tolist() == [[5.0, 1.0, 2.5]]


def test_round_trip_random():
    rng = np.random.default_rng(3)
    p = rng.uniform(-50, 50, (100, 3))
    o = rng.uniform(-5, 5, 3)
    np.testing.assert_allclose(ned_to_enu(enu_to_ned(p, o), o), p, atol=1e-12)


def test_bad_points_raise():
    with pytest.raises(InputError):
        enu_to_ned([[1.0, 2.0]])
    with pytest.raises(InputError):
        enu_to_ned([[1.0, math.nan, 0.0]])


def test_yaw_conversion():
    assert yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing east
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing north
    assert yaw_enu_to_ned(math.pi) == pytest.approx(-math.pi / 2)  # facing west


def test_custom_mode_numbers_of_the_issue():
    assert px4_custom_mode(PX4_MAIN_OFFBOARD) == 393216 == OFFBOARD_MODE
    assert PX4_MAIN_OFFBOARD == 6 and PX4_MAIN_AUTO == 4
    assert PX4_AUTO_LAND == 6 and PX4_AUTO_LOITER == 3
    assert LAND_MODE == (4 << 16) | (6 << 24) == 100925440
    assert HOLD_MODE == (4 << 16) | (3 << 24) == 50593792
    assert decode_custom_mode(393216) == (6, 0)
    assert decode_custom_mode(100925440) == (4, 6)
    assert mode_name(OFFBOARD_MODE) == "OFFBOARD"
    assert mode_name(HOLD_MODE) == "AUTO.LOITER"
    assert mode_name(LAND_MODE) == "AUTO.LAND"


def test_custom_mode_rejects_non_bytes():
    with pytest.raises(ValueError):
        px4_custom_mode(256)


def test_setpoint_type_mask_is_position_and_yaw():
    assert MAV_FRAME_LOCAL_NED == 1
    assert TYPE_MASK_POSITION_YAW == 2552
    ignored = {b for b in range(16) if TYPE_MASK_POSITION_YAW >> b & 1}
    # ignore velocity (bits 3-5), acceleration (6-8) and yaw rate (11); use x, y, z and yaw
    assert ignored == {3, 4, 5, 6, 7, 8, 11}


@pytest.mark.parametrize("ptype,code,value", [(6, "<i", 1), (6, "<i", -7), (5, "<I", 3000000),
                                              (2, "<b", -3), (1, "<B", 200)])
def test_param_value_bit_packed_integers(ptype, code, value):
    raw = struct.pack(code, value).ljust(4, b"\0")
    as_float = struct.unpack("<f", raw)[0]
    assert decode_param_value(as_float, ptype) == value
    if value == 1:  # the classic trap: INT32 1 is not 1.0 on the wire
        assert as_float != 1.0


def test_param_value_real32_untouched():
    assert decode_param_value(0.95, 9) == pytest.approx(0.95)
