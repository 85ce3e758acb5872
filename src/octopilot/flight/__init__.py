"""Flying planned paths: PX4 Offboard over MAVLink (pymavlink) and a simulated PX4 vehicle.

pymavlink (extra ``fly``) is imported only when a link is opened.
"""

from __future__ import annotations

from .follow import FlightPlanError, SetpointFollower, Trajectory, build_trajectory
from .frames import enu_to_ned, ned_to_enu, px4_custom_mode
from .mission import (
    TRACKING_ERROR_BOUND,
    FlightAbortedError,
    FlightResult,
    FlightSession,
    MarginError,
    fly_path,
    path_margin,
    plan_for_flight,
)
from .navigation import NavAccuracy, TrackingBudget, tracking_budget
from .offboard import OffboardClient, VehicleState

__all__ = [
    "fly_path",
    "plan_for_flight",
    "path_margin",
    "FlightSession",
    "MarginError",
    "NavAccuracy",
    "TrackingBudget",
    "tracking_budget",
    "FlightResult",
    "FlightAbortedError",
    "FlightPlanError",
    "TRACKING_ERROR_BOUND",
    "OffboardClient",
    "VehicleState",
    "Trajectory",
    "SetpointFollower",
    "build_trajectory",
    "enu_to_ned",
    "ned_to_enu",
    "px4_custom_mode",
]
