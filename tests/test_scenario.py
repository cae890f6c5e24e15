"""Scenarios: JSON round trip, generators, and one clear error per bad field."""

import json

import pytest

from sim.map import arterial_map
from sim.scenario import DENSITIES, AgentSpec, Scenario, ScenarioError, generate


@pytest.mark.parametrize("density", list(DENSITIES))
def test_generators_counts_deterministic_roundtrip(density, tmp_path):
    a, b = generate(density, 42), generate(density, 42)
    assert a == b
    assert generate(density, 43) != a
    n_v, n_r = DENSITIES[density]
    assert (len(a.vehicles), len(a.robots)) == (n_v, n_r)
    path = tmp_path / "s.json"
    a.save(path)
    assert Scenario.load(path) == a
    assert all(0 <= ag.spawn_t_s <= 10 for ag in a.agents)


def _base():
    return generate("light", 1).to_json()


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.update(colour="red"), "colour"),
        (lambda d: d["agents"][0].update(lanes=1), "agents[0].lanes"),
        (lambda d: d["agents"][0].update(spawn_t_s=12.0), "agents[0].spawn_t_s"),
        (lambda d: d["agents"][0].update(speed_mps=20.0), "agents[0].speed_mps"),
        (lambda d: d["agents"][0].update(lane=7), "agents[0].lane"),
        (lambda d: d["agents"][3].update(corridor=6), "agents[3].corridor"),
        (lambda d: d["agents"][0].update(direction=0), "agents[0].direction"),
        (lambda d: d["agents"][0].update(kind="bus"), "agents[0].kind"),
        (lambda d: d["agents"][0].pop("speed_mps"), "agents[0].speed_mps"),
        (lambda d: d.update(seed=-1), "seed"),
        (lambda d: d.update(version=9), "version"),
    ],
)
def test_bad_fields_are_named(mutate, field):
    data = _base()
    mutate(data)
    with pytest.raises(ScenarioError) as exc:
        Scenario.from_json(data)
    assert exc.value.field == field
    assert "\n" not in str(exc.value)


def test_spawn_inside_another_is_rejected():
    # Two vehicles in lane 0 spawned 0.1 s apart at 5 m/s: the first has moved 0.5 m, far less
    # than a car length (4.7 m), so the second would spawn inside it.
    scen = Scenario((AgentSpec("vehicle", 1.0, 0, 1, 5.0), AgentSpec("vehicle", 1.1, 0, 1, 5.0)))
    with pytest.raises(ScenarioError) as exc:
        scen.validate()
    assert exc.value.field == "agents[1].spawn_t_s"
    # 1 s apart at 5 m/s: 5 m > 4.7 m, clear.
    Scenario((AgentSpec("vehicle", 1.0, 0, 1, 5.0), AgentSpec("vehicle", 2.0, 0, 1, 5.0))).validate()


def test_wrong_lane_direction_and_opposing_robots_rejected():
    with pytest.raises(ScenarioError, match="direction"):
        Scenario((AgentSpec("vehicle", 0.0, 2, 1, 5.0),)).validate()
    with pytest.raises(ScenarioError) as exc:
        Scenario((AgentSpec("robot", 0.0, 1, 1, 1.0), AgentSpec("robot", 5.0, 1, -1, 1.0))).validate()
    assert exc.value.field == "agents[1].direction"


def test_not_json_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(ScenarioError) as exc:
        Scenario.load(p)
    assert exc.value.field == "<file>"


def test_map_conflict_points_from_geometry():
    pts = arterial_map().conflict_points()
    vr = [p for p in pts if p.kind == "vehicle-robot"]
    rr = [p for p in pts if p.kind == "robot-robot"]
    assert len(vr) == 24  # 4 lanes x 6 corridors
    assert len(rr) == 5  # each diagonal crosses P-4 and P+4, and the diagonals cross at the origin
    xy = {(round(p.xy_m[0], 6), round(p.xy_m[1], 6)) for p in vr}
    # The D-up diagonal (y = x) crosses the E-inner lane (y = -1.75) at (-1.75, -1.75).
    assert (-1.75, -1.75) in xy and (-4.0, 5.25) in xy
    origin = [p for p in rr if abs(p.xy_m[0]) < 1e-9 and abs(p.xy_m[1]) < 1e-9]
    assert len(origin) == 1 and origin[0].s_a_m == pytest.approx(15.556349, abs=1e-6)  # half of 22 sqrt 2
    assert json.dumps([p.xy_m for p in pts])  # plain floats
