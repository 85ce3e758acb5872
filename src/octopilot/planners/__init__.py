"""Planners: every one behind the same interface (:class:`Planner`), found by name in a registry."""

from __future__ import annotations

import importlib

from .base import (
    Planner,
    PlanResult,
    PlanStatus,
    RawPlan,
    available_planners,
    get_planner,
    make_planner,
    plan,
    register_planner,
)

__all__ = [
    "Planner",
    "PlanResult",
    "PlanStatus",
    "RawPlan",
    "available_planners",
    "get_planner",
    "make_planner",
    "plan",
    "register_planner",
]

# Modules whose import registers planners (ompl_planners registers nothing without OMPL).
_PLANNER_MODULES = ("astar", "thetastar", "rrt_star", "ompl_planners")
_loaded = False


def _load_all() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for mod in _PLANNER_MODULES:
        importlib.import_module(f"{__name__}.{mod}")
