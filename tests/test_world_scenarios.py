"""Scenario layouts (MUTCD geometry, placement), spec lists and determinism of the simulator."""

import numpy as np
import pytest

from truckvla.world.road import FT, MPH, R_MIN, road_curvature, to_road
from truckvla.world.scenarios import make_scenario, scenario_specs, taper_length_ft
from truckvla.world.simulate import simulate
from truckvla.world.types import FAMILIES, ScenarioSpec
from truckvla.world.validation import ego_road_coords


def _specs(vehicle, n=12, duration=12.0, seed=5):
    return scenario_specs("t", {f: n for f in FAMILIES}, vehicle, duration, seed)


def test_scenario_specs_ids_and_seeds():
    specs = scenario_specs("targeted", {"accident": 3, "construction": 2}, "truck", 12.0, base_seed=1)
    assert [s.scenario_id for s in specs] == [
        "targeted-construction-0000",
        "targeted-construction-0001",
        "targeted-accident-0000",
        "targeted-accident-0001",
        "targeted-accident-0002",
    ]
    assert all(s.vehicle == "truck" and s.duration_s == 12.0 for s in specs)
    assert len({s.seed for s in specs}) == len(specs)
    assert specs == scenario_specs("targeted", {"accident": 3, "construction": 2}, "truck", 12.0, base_seed=1)

    class Mix:  # an object with family attributes (like config.CorpusMix) works as well
        construction, accident, general = 2, 3, 0

    assert scenario_specs("targeted", Mix(), "truck", 12.0, 1) == specs
    other = scenario_specs("test", {"accident": 3, "construction": 2}, "truck", 12.0, base_seed=1)
    assert not {s.seed for s in specs} & {s.seed for s in other}  # corpora never share a world


def test_road_geometry():
    for spec in _specs("truck", n=6):
        road = make_scenario(spec).road
        assert 3 <= road.n_lanes <= 4 and road.lane_width == pytest.approx(3.66)
        assert np.allclose(np.diff(road.s), 0.5)
        kappa = np.abs(road_curvature(road))
        assert kappa.max() <= 1.0 / R_MIN + 1e-6
        # clothoid transitions: curvature changes gradually, never in a step
        assert np.abs(np.diff(kappa)).max() < 1.0 / R_MIN / 100
        assert road.s[-1] > 200.0 + 34.0 * spec.duration_s + 300.0


def test_work_zone_follows_mutcd():
    seen = 0
    for spec in _specs("truck", n=20)[:20]:
        scn = make_scenario(spec)
        (c,) = scn.closures
        limit_mph = round(scn.road.speed_limit / MPH)
        expected = taper_length_ft(12.0, limit_mph) * FT  # W = 12 ft lanes, S >= 45 mph: L = W S
        assert c.s_full - c.s_start == pytest.approx(expected, rel=0.01)
        assert float(scn.info["taper_length_m"]) == pytest.approx(expected, rel=0.01)
        devices = [o for o in scn.statics if o.kind in ("cone", "barrel")]
        s, _ = to_road(scn.road, np.array([o.x for o in devices]), np.array([o.y for o in devices]))
        taper = np.sort(s[(s >= c.s_start - 0.5) & (s <= c.s_full + 0.5)])
        assert len(taper) >= 10
        assert np.diff(taper).max() <= limit_mph * FT + 0.01  # MUTCD 6F.63: spacing <= S ft in the taper
        tangent = np.sort(s[(s > c.s_full + 1.0) & (s < c.s_end - 35.0)])
        wz_mph = float(scn.info["work_zone_limit_mps"]) / MPH
        assert np.diff(tangent).max() <= 2 * wz_mph * FT + 0.01  # <= 2S ft along the tangent
        assert any(o.kind == "arrow_board" and o.flashing for o in scn.statics)
        wz = min(scn.road.speed_limit, float(scn.info["work_zone_limit_mps"]))
        assert scn.limit.min() == pytest.approx(wz, abs=0.01)
        seen += 1
    assert seen == 20


def test_incident_scenes_have_responders():
    for spec in [s for s in _specs("car", n=15) if s.family == "accident"]:
        scn = make_scenario(spec)
        kinds = [a.kind for a in scn.actors]
        assert "emergency" in kinds and "stopped_car" in kinds
        assert any(a.flashing for a in scn.actors if a.kind == "emergency")
        assert any(o.kind in ("flare", "cone") for o in scn.statics)
        (c,) = scn.closures
        for a in scn.actors:  # everything of the scene stays inside the closed region
            s, d = to_road(scn.road, a.poses[:, 0], a.poses[:, 1])
            assert (s > c.s_start).all() and (s < c.s_end).all()
            assert (d > c.d_lo).all() and (d < c.d_hi).all()


def test_same_spec_same_drive_and_seeds_differ():
    spec = ScenarioSpec("t-construction-0000", "construction", "truck", 987, 12.0)
    a, b = simulate(spec), simulate(spec)
    assert np.array_equal(a.ego, b.ego) and np.array_equal(a.trailer_yaw, b.trailer_yaw)
    assert len(a.actors) == len(b.actors)
    assert all(np.array_equal(x.poses, y.poses) for x, y in zip(a.actors, b.actors, strict=True))
    assert a.statics == b.statics and a.info == b.info
    c = simulate(ScenarioSpec("t-construction-0000", "construction", "truck", 988, 12.0))
    assert c.ego.shape == a.ego.shape and not np.allclose(c.ego, a.ego)


def test_drive_contract():
    for vehicle in ("truck", "car"):
        spec = _specs(vehicle, n=1)[0]
        d = simulate(spec)
        n = int(round(spec.duration_s * 10)) + 1
        assert d.t.shape == (n,) and np.allclose(np.diff(d.t), 0.1)
        assert d.ego.shape == (n, 4) and d.trailer_yaw.shape == (n,)
        assert np.isnan(d.trailer_yaw).all() == (vehicle == "car")
        assert all(a.poses.shape == (n, 3) for a in d.actors)
        assert all(isinstance(v, str) for v in d.info.values())
        assert {"family", "vehicle", "seed", "speed_limit_mps", "closure_lanes"} <= set(d.info)
        assert np.abs(d.ego[:, 2]).max() <= np.pi


@pytest.mark.parametrize("vehicle", ["truck", "car"])
def test_event_happens_within_the_drive(vehicle):
    """The ego reaches the closure (devices start) within the drive, or - starting in the closed lane -
    merges out of it within the drive (a truck that finds no gap slows and waits, never enters)."""
    merged = must = 0
    for spec in [s for s in _specs(vehicle, n=16) if s.family != "general"]:
        scn = make_scenario(spec)
        d = simulate(spec)
        s, dd = ego_road_coords(d)
        (c,) = scn.closures
        if scn.ego_lane in c.lanes:
            must += 1
            merged += abs(dd[-1] - dd[0]) > 1.0
        else:
            assert s[-1] > c.s_start - 5.0
    assert must >= 8 and merged >= 0.75 * must
