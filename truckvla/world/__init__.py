"""The embedded default world: a highway with work zones, incident scenes and traffic, driven by an
expert truck (or car) driver, logged like a real drive.

    from truckvla.world import scenario_specs, simulate
    drive = simulate(scenario_specs("demo", {"construction": 1}, "truck", 12.0, base_seed=0)[0])
"""

from truckvla.world.scenarios import Closure, Scenario, make_scenario, scenario_specs
from truckvla.world.simulate import simulate, simulate_scenario
from truckvla.world.types import (
    CAMERAS,
    FAMILIES,
    VEHICLES,
    Actor,
    CarGeometry,
    Drive,
    Road,
    ScenarioSpec,
    StaticObject,
    TruckGeometry,
)
from truckvla.world.validation import plot_world_validation, world_validation
from truckvla.world.vehicles import footprint_boxes, trailer_pose

__all__ = [
    "CAMERAS",
    "FAMILIES",
    "VEHICLES",
    "Actor",
    "CarGeometry",
    "Closure",
    "Drive",
    "Road",
    "Scenario",
    "ScenarioSpec",
    "StaticObject",
    "TruckGeometry",
    "footprint_boxes",
    "make_scenario",
    "plot_world_validation",
    "scenario_specs",
    "simulate",
    "simulate_scenario",
    "trailer_pose",
    "world_validation",
]
