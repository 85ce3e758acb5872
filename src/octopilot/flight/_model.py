"""Point-mass multirotor with PX4's cascaded position/velocity P loops (internal to the sim)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MulticopterParams", "MulticopterModel"]


@dataclass(frozen=True)
class MulticopterParams:
    """Control and limit figures of the simulated multirotor, named after PX4's parameters.

    Defaults are PX4 v1.14's multicopter defaults, so the sim lags behind a moving position
    setpoint the way a PX4 vehicle does (about ``v / xy_p`` metres).
    """

    xy_p: float = 0.95  # MPC_XY_P, 1/s
    z_p: float = 1.0  # MPC_Z_P, 1/s
    xy_vel_p: float = 1.8  # MPC_XY_VEL_P_ACC, 1/s
    z_vel_p: float = 4.0  # MPC_Z_VEL_P_ACC, 1/s
    xy_vel_max: float = 12.0  # MPC_XY_VEL_MAX, m/s
    z_vel_max_up: float = 3.0  # MPC_Z_VEL_MAX_UP, m/s
    z_vel_max_dn: float = 1.5  # MPC_Z_VEL_MAX_DN, m/s
    acc_hor_max: float = 5.0  # MPC_ACC_HOR_MAX, m/s^2
    acc_up_max: float = 4.0  # MPC_ACC_UP_MAX, m/s^2
    acc_down_max: float = 3.0  # MPC_ACC_DOWN_MAX, m/s^2
    land_speed: float = 0.7  # MPC_LAND_SPEED, m/s
    yaw_rate_max: float = math.radians(60.0)  # MPC_YAWRAUTO_MAX, rad/s


class MulticopterModel:
    """State (NED position, velocity, yaw) of one multirotor and its controller.

    ``step(dt, target, vz_target=None)`` integrates ``dt`` seconds towards the NED position
    ``target``; with ``vz_target`` the vertical axis tracks that climb rate instead (AUTO.LAND).
    The ground is the plane ``d = 0``: the vehicle cannot go below it and stops on it.
    """

    def __init__(self, params: MulticopterParams | None = None) -> None:
        self.params = params or MulticopterParams()
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.yaw = 0.0

    def step(self, dt: float, target: np.ndarray, yaw_target: float | None = None,
             vz_target: float | None = None, thrust: bool = True) -> None:
        p = self.params
        if not thrust:  # disarmed: sits where it is, falls if airborne
            acc = np.array([0.0, 0.0, 9.81]) - 0.5 * self.vel
        else:
            err = np.asarray(target, dtype=np.float64) - self.pos
            v_sp = np.empty(3)
            v_sp[:2] = p.xy_p * err[:2]
            h = math.hypot(v_sp[0], v_sp[1])
            if h > p.xy_vel_max:
                v_sp[:2] *= p.xy_vel_max / h
            vz = p.z_p * err[2] if vz_target is None else vz_target
            v_sp[2] = min(max(vz, -p.z_vel_max_up), p.z_vel_max_dn)
            acc = np.empty(3)
            acc[:2] = p.xy_vel_p * (v_sp[:2] - self.vel[:2])
            a = math.hypot(acc[0], acc[1])
            if a > p.acc_hor_max:
                acc[:2] *= p.acc_hor_max / a
            acc[2] = min(max(p.z_vel_p * (v_sp[2] - self.vel[2]), -p.acc_up_max), p.acc_down_max)
            if self.pos[2] >= 0.0 and acc[2] >= 0.0:
                acc[:2] = 0.0  # standing on the ground: no sideways taxiing before lift-off
            if yaw_target is not None and math.isfinite(yaw_target):
                dyaw = math.atan2(math.sin(yaw_target - self.yaw), math.cos(yaw_target - self.yaw))
                lim = p.yaw_rate_max * dt
                self.yaw += min(max(dyaw, -lim), lim)
                self.yaw = math.atan2(math.sin(self.yaw), math.cos(self.yaw))
        self.vel += acc * dt
        self.pos += self.vel * dt
        if self.pos[2] >= 0.0:  # on the ground: no sinking, no sliding
            self.pos[2] = 0.0
            if self.vel[2] > 0.0:
                self.vel[:] = 0.0

    @property
    def on_ground(self) -> bool:
        return self.pos[2] > -0.05 and float(np.linalg.norm(self.vel)) < 0.2
