"""Generated formations (`--followers N --shape S --spacing M`): geometry, scenario and CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gcs_formation.cli.main import main
from gcs_formation.log.metrics import summarize
from gcs_formation.scenario.model import ScenarioError
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.scenario.shapes import SHAPES, ShapeError, formation_offsets, min_separation_m
from gcs_formation.simulate import simulate


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("n", [1, 2, 7, 20, 100, 200])
def test_every_shape_keeps_every_slot_a_spacing_apart(shape: str, n: int) -> None:
    off = formation_offsets(shape, n, 1.5)
    assert off.shape == (n, 3)
    assert np.isfinite(off).all()
    assert min_separation_m(off) >= 1.5 - 1e-9
    assert len({tuple(np.round(o, 9)) for o in off}) == n


def test_shapes_have_their_geometry() -> None:
    grid = formation_offsets("grid", 9, 1.0)
    assert sorted(set(grid[:, 0])) == [1.0, 2.0, 3.0]  # three rows behind the leader
    assert sorted(set(grid[:, 1])) == [-1.0, 0.0, 1.0]
    line = formation_offsets("line", 4, 2.0)
    assert np.allclose(line[:, 0], 0.0) and sorted(line[:, 1]) == [-4.0, -2.0, 2.0, 4.0]
    vee = formation_offsets("vee", 4, 1.0)
    assert np.allclose(np.abs(vee[:, 0]), np.abs(vee[:, 1]))  # on the 45-degree arms
    assert (vee[:, 0] > 0).all()
    ring = formation_offsets("ring", 12, 1.0)
    r = np.hypot(ring[:, 0], ring[:, 1])
    assert np.allclose(r, r[0]) and r[0] == pytest.approx(1.0 / (2 * math.sin(math.pi / 12)))


@pytest.mark.parametrize("bad", [("blob", 3, 1.0), ("grid", 0, 1.0), ("grid", 254, 1.0), ("ring", 3, 0.0),
                                 ("vee", 3, float("nan"))])
def test_impossible_formations_are_refused(bad: tuple[str, int, float]) -> None:
    with pytest.raises(ShapeError):
        formation_offsets(*bad)


def test_with_followers_builds_a_scenario_that_starts_under_its_slots() -> None:
    base = load_scenario("swarm21")
    sc = base.with_followers(30, "ring", 1.2)
    assert len(sc.vehicles) == 31 and sc.name == "swarm21-ring30"
    ids = [v.sysid for v in sc.vehicles]
    assert len(set(ids)) == 31 and all(1 <= s <= 254 for s in ids)
    lead = sc.vehicles[sc.leader_index]
    template = next(v for v in base.vehicles if v.role == "follower")
    for v in sc.vehicles:
        if v.role == "leader":
            continue
        off = v.offsets.sample_acc(0.0)[0]
        start = np.asarray(v.initial.pos_enu_m)
        # P_F = P_L - R(yaw_L) L_d, on the ground (leader's yaw 0 here)
        assert np.allclose(start[:2], np.asarray(lead.initial.pos_enu_m)[:2] - off[:2])
        assert start[2] == template.initial.pos_enu_m[2]
        assert v.true_params == template.true_params and v.wind == template.wind
    with pytest.raises(ScenarioError, match="shape"):
        base.with_followers(3, "blob", 1.0)


@pytest.mark.slow
def test_a_generated_formation_flies_in_process() -> None:
    sc = load_scenario("swarm21").with_followers(8, "vee", 1.0)
    rec, wall = simulate(sc, duration_s=8.0)
    summary = summarize(rec, sc.name, wall, sc.metrics_from_s)
    followers = [v for v in summary["vehicles"] if v["role"] == "follower"]
    assert len(followers) == 8
    for v in followers:  # the swarm21 path and wind: a few cm, like the hand-written rows
        assert max(v["rms_error_m"]) < 0.06, v
        assert not v["saturated"]


def test_the_command_line_generates_and_refuses(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--scenario", "swarm21", "--followers", "3", "--shape", "line", "--spacing", "2",
                 "--duration", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenario"] == "swarm21-line3" and len(out["vehicles"]) == 4
    assert main(["simulate", "--scenario", "swarm21", "--followers", "0", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "followers" in err and "Traceback" not in err
