"""The one error hierarchy of octopilot.

Every error a user can cause derives from :class:`OctopilotError`; the CLI prints its message
on one line (``octopilot: error: ...``) and exits with code 2. Errors about values a caller
passed also derive from :class:`ValueError`, so plain Python code can catch them as such.
"""

from __future__ import annotations

__all__ = [
    "OctopilotError",
    "InputError",
    "MapFormatError",
    "OutOfBoundsError",
    "PlanningError",
    "NoPathError",
    "InvalidStartError",
    "InvalidGoalError",
    "PlanningTimeoutError",
    "UnsafePathError",
    "UnknownPlannerError",
    "WorldError",
    "ModelNotFoundError",
    "SuiteError",
    "FlightError",
    "VehicleTimeoutError",
    "CommandRejectedError",
]


def first_line(exc: BaseException, limit: int = 200) -> str:
    """The first line of an exception's text (its type's name if it has none), for the one
    line a third-party library's failure becomes in our own error."""
    text = str(exc).strip().splitlines()
    return text[0][:limit] if text else type(exc).__name__


class OctopilotError(Exception):
    """Root of every error octopilot raises on purpose."""


class InputError(OctopilotError, ValueError):
    """A value passed in has the wrong shape, type or range (NaN, min >= max, radius <= 0...)."""


class MapFormatError(OctopilotError):
    """A map file is missing, truncated, of an unsupported tree type, or not a map at all."""


class OutOfBoundsError(InputError):
    """A point lies outside the map's bounds."""


class PlanningError(OctopilotError):
    """Base of the planning failures the convenience API raises."""


class NoPathError(PlanningError):
    """The planner found no collision-free path (the goal may be unreachable)."""


class InvalidStartError(PlanningError, InputError):
    """The start is outside the bounds or in collision for the vehicle's radius."""


class InvalidGoalError(PlanningError, InputError):
    """The goal is outside the bounds or in collision for the vehicle's radius."""


class PlanningTimeoutError(PlanningError):
    """The planner hit its time or iteration limit before finding a path."""


class UnsafePathError(PlanningError):
    """A planner produced a path that failed re-verification: a planner bug, never returned."""


class UnknownPlannerError(InputError):
    """No planner is registered under the requested name."""


class WorldError(OctopilotError):
    """A Gazebo world or model could not be read (malformed XML, bad geometry, missing mesh)."""


class ModelNotFoundError(WorldError):
    """A ``model://`` URI names a model that is in none of the searched folders."""


class SuiteError(OctopilotError):
    """A scenario suite file is malformed or inconsistent with its map."""


class FlightError(OctopilotError):
    """A flight could not be carried out or had to be aborted."""


class VehicleTimeoutError(FlightError):
    """The vehicle did not answer (no heartbeat, no position stream) in time."""


class CommandRejectedError(FlightError):
    """The autopilot rejected a MAVLink command (COMMAND_ACK result other than accepted)."""
