"""X-configuration mixer, saturation and prioritised allocation (SPEC 2, 5a), against the rotor
geometry, numbered as PX4 and ArduPilot number a quad-X: 1 front-right, 2 rear-left, 3 front-left,
4 rear-right, arm l at 45 deg, 1 and 2 counter-clockwise."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sitl_plant.physics.params import VehicleParams, pack_params
from sitl_plant.physics.rotors import (
    SPIN_SIGN,
    allocate,
    mix,
    mix_checked,
    mix_fleet,
    rotor_thrusts,
    saturated_bits,
    wrench,
    wrench_fleet,
)

VP = VehicleParams().varied(1.05, 1.05)
P = pack_params([VP])[0]
D = VP.arm_m / math.sqrt(2.0)
F_MAX = VP.c_thrust * VP.rotor_speed_max**2
ROTOR_POS = np.array([[D, -D, 0.0], [-D, D, 0.0], [D, D, 0.0], [-D, -D, 0.0]])
REACTION = np.array([-1.0, -1.0, 1.0, 1.0])  # CCW rotors (1, 2) push the body clockwise (-z)


def wrench_spec(w: np.ndarray) -> tuple[float, np.ndarray]:
    f = VP.c_thrust * w**2
    tau = np.sum([np.cross(ROTOR_POS[i], [0.0, 0.0, f[i]]) for i in range(4)], axis=0)
    tau[2] += float(np.sum(REACTION * VP.c_rotor_drag * w**2))
    return float(f.sum()), tau


def wrench_matrix() -> np.ndarray:
    """(T, tau) = A f for rotor thrusts f, from the geometry: tau = sum r_i x (0, 0, f_i) + reaction."""
    k = VP.c_rotor_drag / VP.c_thrust
    return np.vstack([np.ones(4), ROTOR_POS[:, 1], -ROTOR_POS[:, 0], k * REACTION])


def rotor_f(thrust: float, tau: np.ndarray) -> np.ndarray:
    """Per-rotor thrusts that the (unclamped) mixer must produce, solved from the geometry."""
    return np.linalg.solve(wrench_matrix(), np.array([thrust, *tau]))


@pytest.mark.parametrize("i", range(4))
def test_single_rotor_wrench_is_r_cross_f(i):
    w = np.zeros(4)
    w[i] = 20.0
    thrust, tau = wrench(w, P)
    exp_t, exp_tau = wrench_spec(w)
    assert thrust == pytest.approx(exp_t, rel=1e-14)
    np.testing.assert_allclose(tau, exp_tau, rtol=1e-12, atol=1e-15)
    # Rotor 1 (front-right) rolls right side up (-x) and pitches nose up (-y torque, FLU).
    signs = [(-1, -1, -1), (1, 1, -1), (1, -1, 1), (-1, 1, 1)][i]
    assert tuple(np.sign(tau).astype(int)) == signs


def test_spin_sign_matches_the_reaction_torque():
    """A positive yaw torque demand speeds up the clockwise rotors (3, 4): Omega_r goes negative."""
    w = mix(VP.mass_kg * 9.81, np.array([0.0, 0.0, 0.05]), P)
    assert w[2] > w[0] and w[3] > w[1] and np.isclose(w[0], w[1]) and np.isclose(w[2], w[3])
    assert float(SPIN_SIGN @ w) < 0.0
    np.testing.assert_array_equal(SPIN_SIGN, [1.0, 1.0, -1.0, -1.0])


def test_mixer_inverts_the_geometry():
    rng = np.random.default_rng(0)
    for _ in range(50):
        thrust = rng.uniform(0.0, 30.0)
        tau = rng.uniform(-1.0, 1.0, 3) * (1.0, 1.0, 0.1)
        np.testing.assert_allclose(rotor_thrusts(thrust, tau, P), rotor_f(thrust, tau), rtol=1e-12, atol=1e-12)


def test_mixer_round_trips_reachable_wrenches():
    rng = np.random.default_rng(1)
    for _ in range(200):
        w = rng.uniform(0.02, 0.98, 4) * VP.rotor_speed_max
        thrust, tau = wrench(w, P)
        w2 = mix(thrust, tau, P)
        np.testing.assert_allclose(w2, w, rtol=0, atol=1e-9)
        thrust2, tau2 = wrench(w2, P)
        assert thrust2 == pytest.approx(thrust, abs=1e-9)
        np.testing.assert_allclose(tau2, tau, rtol=0, atol=1e-9)


def test_mixer_saturates_each_rotor():
    rng = np.random.default_rng(2)
    for _ in range(300):
        thrust = rng.uniform(-20.0, 60.0)
        tau = rng.normal(0.0, 3.0, 3)
        w = mix(thrust, tau, P)
        assert np.all(w >= 0.0) and np.all(w <= VP.rotor_speed_max)
        f = rotor_f(thrust, tau)
        exp = np.sqrt(np.clip(f, 0.0, F_MAX) / VP.c_thrust)
        np.testing.assert_allclose(w, exp, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(mix(1e3, np.zeros(3), P), np.full(4, VP.rotor_speed_max))
    np.testing.assert_array_equal(mix(-1.0, np.zeros(3), P), np.zeros(4))


def _check_allocation(thrust: float, tau: np.ndarray) -> tuple[float, float]:
    """Allocation invariants; returns the roll/pitch and yaw scale factors."""
    t, out, cut = allocate(thrust, tau, P)
    assert t == min(max(thrust, 0.0), 4.0 * F_MAX)  # thrust kept (clamped only to what exists)
    # Roll/pitch scaled together (direction kept), yaw on its own; never amplified or flipped.
    s_rp = math.hypot(out[0], out[1]) / math.hypot(tau[0], tau[1]) if math.hypot(tau[0], tau[1]) else 1.0
    s_y = out[2] / tau[2] if tau[2] else 1.0
    assert 0.0 <= s_rp <= 1.0 + 1e-12 and 0.0 <= s_y <= 1.0 + 1e-12  # a torque is never flipped, not even by an ulp
    np.testing.assert_allclose(out[:2], s_rp * tau[:2], rtol=0, atol=1e-12)
    # Reachable: every rotor within [0, f_max], and the actuators produce exactly that.
    f = rotor_f(t, out)
    assert np.all(f >= -1e-9) and np.all(f <= F_MAX + 1e-9)
    t2, tau2 = wrench(mix(t, out, P), P)
    assert abs(t2 - t) < 1e-9
    np.testing.assert_allclose(tau2, out, rtol=0, atol=1e-9)
    assert cut == (t != thrust or s_rp < 1.0 - 1e-12 or s_y < 1.0 - 1e-12)
    return s_rp, s_y


def _check_optimal(thrust: float, tau: np.ndarray) -> tuple[float, float]:
    """`_check_allocation`, and a cut demand cut no more than needed, in priority order: the 2-variable
    LP optimum. Returns the roll/pitch and yaw scale factors."""
    s_rp, s_y = _check_allocation(thrust, tau)
    if s_rp < 1.0 or s_y < 1.0:
        s_ref, u_ref = _lexicographic_scales(min(max(thrust, 0.0), 4.0 * F_MAX), tau)
        assert s_rp == pytest.approx(s_ref, abs=1e-9)
        assert s_y == pytest.approx(u_ref, abs=1e-7)
    return s_rp, s_y


def _check_random_demands(n: int, seed: int) -> tuple[int, int]:
    """`_check_optimal` on n random large demands; returns how many had roll/pitch and how many had yaw cut."""
    rng = np.random.default_rng(seed)
    n_cut_rp = n_cut_y = 0
    for _ in range(n):
        thrust = rng.uniform(-5.0, 40.0)
        tau = rng.normal(0.0, 2.0, 3) * (1.0, 1.0, 0.2)
        s_rp, s_y = _check_optimal(thrust, tau)
        n_cut_rp += s_rp < 1.0
        n_cut_y += s_y < 1.0
    return n_cut_rp, n_cut_y


@pytest.mark.slow
def test_allocate_keeps_thrust_and_is_reachable_for_random_large_demands():
    n_cut_rp, n_cut_y = _check_random_demands(300, seed=3)
    assert n_cut_rp > 50 and n_cut_y > 50  # the demands really were out of reach


def test_allocate_cuts_no_more_than_needed_for_a_few_demands():
    """The fast subset's share of the above: 30 demands, each checked, the cut ones against the LP."""
    n_cut_rp, n_cut_y = _check_random_demands(30, seed=8)
    assert n_cut_rp > 5 and n_cut_y > 5


@pytest.mark.parametrize(("thrust", "tau"), [(19.93, (-2.06, -2.09, 0.11)), (17.26, (4.46, -1.53, 0.37)),
                                             (1.55, (0.85, 0.74, 0.15))])
def test_allocate_after_roll_pitch_leaves_a_rotor_at_the_edge(thrust, tau):
    """Roll/pitch cut so that a rotor ends at 0 or f_max (up to rounding, either side): the yaw then
    gets what is left of its share, no less (the LP), and never a negative one."""
    _check_optimal(thrust, np.array(tau))


def test_allocate_checks_each_rotor_with_its_own_yaw_share():
    """Roll/pitch push rotor 4 down, a negative yaw demand pushes it further: out of reach as asked,
    although the same demand with the yaw's signs flipped would fit."""
    a, y = 0.5, -0.8  # per-rotor thrusts of roll/pitch (0, 0, a, -a) and of yaw y (-1, -1, 1, 1)
    f_rp, f_y = np.array([0.0, 0.0, a, -a]), y * np.array([-1.0, -1.0, 1.0, 1.0])
    tau = (wrench_matrix() @ (f_rp + f_y))[1:]
    assert np.all((1.0 + f_rp - f_y >= 0.0) & (1.0 + f_rp - f_y <= F_MAX))  # flipped: it fits
    assert (1.0 + f_rp + f_y)[3] < 0.0
    s_rp, s_y = _check_optimal(4.0, tau)
    assert s_rp < 1.0 or s_y < 1.0


@pytest.mark.parametrize("yaw_sign", [1.0, -1.0])
def test_allocate_counts_on_the_yaw_demand_of_either_sign(yaw_sign):
    """Roll/pitch alone would take rotor 1 (or 3) below zero at more than half their scale; the yaw
    demand lifts it, so the largest roll/pitch scale is 0.9 (1 - 2 s + 0.8 >= 0), not 0.5."""
    f_rp = np.array([-2.0, 2.0, 0.0, 0.0]) if yaw_sign < 0 else np.array([0.0, 0.0, -2.0, 2.0])
    f_y = 0.8 * yaw_sign * np.array([-1.0, -1.0, 1.0, 1.0])  # negative yaw: rotors 1, 2 up
    tau = (wrench_matrix() @ (f_rp + f_y))[1:]
    assert np.sign(tau[2]) == yaw_sign
    s_rp, s_y = _check_optimal(4.0, tau)  # 1 N a rotor
    assert s_rp == pytest.approx(0.9, abs=1e-12) and s_y == pytest.approx(1.0, abs=1e-12)


def test_a_clamped_thrust_alone_is_a_cut():
    for thrust, t in ((1e3, 4.0 * F_MAX), (-3.0, 0.0)):
        assert allocate(thrust, np.zeros(3), P) == (pytest.approx(t), pytest.approx(np.zeros(3)), True)
    assert allocate(4.0 * F_MAX, np.zeros(3), P)[2] is False


def _lexicographic_scales(t: float, tau: np.ndarray) -> tuple[float, float]:
    """Reference by linear programming: the largest roll/pitch scale s in [0, 1] for which some yaw
    scale u in [0, 1] keeps every rotor in [0, f_max], then the largest u at that s."""
    from scipy.optimize import linprog  # here: scipy.optimize takes a second to import, and only this needs it

    base = np.full(4, 0.25 * t)
    a = rotor_f(0.0, np.array([tau[0], tau[1], 0.0]))  # per-rotor thrust of the roll/pitch demand
    b = rotor_f(0.0, np.array([0.0, 0.0, tau[2]]))
    A = np.vstack([np.column_stack([a, b]), -np.column_stack([a, b])])
    ub = np.concatenate([F_MAX - base, base])
    r = linprog([-1.0, 0.0], A_ub=A, b_ub=ub, bounds=[(0, 1), (0, 1)], method="highs")
    s = float(r.x[0])
    r = linprog([0.0, -1.0], A_ub=A, b_ub=ub, bounds=[(s - 1e-12, s), (0, 1)], method="highs")
    return s, float(r.x[1])


def test_allocate_returns_reachable_demands_unchanged():
    rng = np.random.default_rng(4)
    for _ in range(200):
        w = rng.uniform(0.05, 0.95, 4) * VP.rotor_speed_max
        thrust, tau = wrench(w, P)
        t, out, cut = allocate(thrust, tau, P)
        assert t == thrust and not cut
        np.testing.assert_array_equal(out, tau)


def test_allocate_priority_roll_pitch_before_yaw():
    hover = VP.mass_kg * 9.81
    # Reachable roll/pitch, impossible yaw: roll/pitch untouched, yaw cut.
    t, out, cut = allocate(hover, np.array([0.2, -0.1, 5.0]), P)
    assert cut and t == hover
    np.testing.assert_array_equal(out[:2], [0.2, -0.1])
    assert 0.0 <= out[2] < 5.0
    # Impossible roll: thrust still kept, roll/pitch scaled (ratio kept), yaw gets what is left.
    t, out, cut = allocate(hover, np.array([10.0, 5.0, 0.05]), P)
    assert cut and t == hover
    assert out[0] == pytest.approx(2.0 * out[1], rel=1e-12) and 0.0 < out[0] < 10.0
    assert 0.0 <= out[2] <= 0.05
    # Thrust beyond 4 f_max is clamped; any torque then has no room left.
    t, out, cut = allocate(1e3, np.array([0.1, 0.1, 0.01]), P)
    assert cut and t == pytest.approx(4.0 * F_MAX) and np.all(np.abs(out) < 1e-12)
    t, out, cut = allocate(-3.0, np.array([0.1, 0.0, 0.0]), P)
    assert cut and t == 0.0 and np.all(out == 0.0)
    # Plain per-rotor clamping would change the thrust here; allocation does not.
    tau = np.array([10.0, 0.0, 0.0])
    assert wrench(mix(hover, tau, P), P)[0] != pytest.approx(hover, rel=1e-3)
    t, out, _ = allocate(hover, tau, P)
    assert wrench(mix(t, out, P), P)[0] == pytest.approx(hover, abs=1e-9)


def test_allocate_is_continuous_across_the_reachable_boundary():
    """Low thrust, a diagonal roll/pitch demand that only fits with the help of the yaw demand: as the
    yaw demand grows past what fits, the roll/pitch torque must not jump."""
    t = 4.0  # 1 N per rotor, f_max about 6.4 N
    k = VP.c_rotor_drag / VP.c_thrust
    d = D
    tau_xy = 1.5 * 4.0 * d / 2.0  # rotors 3, 4 (front-left, rear-right) asked for +-1.5 N (1, 2 nothing)
    assert rotor_f(t, np.array([tau_xy, -tau_xy, 0.0]))[3] < 0.0  # unreachable without yaw
    yaws = np.linspace(0.0, 4.0 * k * 3.0, 2001)  # rotors 3, 4 up, 1, 2 down by up to 3 N
    outs = np.array([allocate(t, np.array([tau_xy, -tau_xy, tz]), P)[1] for tz in yaws])
    assert np.any(outs[:, 0] == tau_xy) and np.any(outs[:, 0] < 0.9 * tau_xy)  # both regimes seen
    step = np.max(np.abs(np.diff(outs, axis=0)), axis=0)
    assert step[0] < 1e-3 and step[2] < 1e-3, step
    for tz, out in zip(yaws, outs, strict=True):
        t2, tau2 = wrench(mix(t, out, P), P)
        assert abs(t2 - t) < 1e-9 and np.allclose(tau2, out, atol=1e-9)
        assert abs(out[2]) <= abs(tz) + 1e-15


# --- the fleet kernels: each row is the single-vehicle function with that vehicle's own parameters -----

VP2 = dataclasses.replace(VehicleParams(), c_thrust=0.0052, c_rotor_drag=1.1e-4, arm_m=0.2, rotor_speed_max=33.0)
P2 = pack_params([VP, VP2])
F_MAX2 = np.array([F_MAX, VP2.c_thrust * VP2.rotor_speed_max**2])


def test_wrench_fleet_and_mix_fleet_are_wrench_and_mix_per_vehicle():
    rng = np.random.default_rng(6)
    w = rng.uniform(0.0, 30.0, (2, 4))
    rows = wrench_fleet(w, P2)
    assert rows.shape == (2, 4)  # thrust and the three torques
    for i in range(2):
        thrust, tau = wrench_spec(w[i]) if i == 0 else wrench(w[i], P2[1])
        assert rows[i, 0] == pytest.approx(thrust, rel=1e-13)
        np.testing.assert_allclose(rows[i, 1:4], tau, rtol=1e-12, atol=1e-15)
    assert rows[1, 0] == pytest.approx(VP2.c_thrust * np.sum(w[1] ** 2), rel=1e-13)  # its own c_thrust
    out = np.full((2, 4), np.nan)
    mix_fleet(rows, P2, out)
    for i in range(2):
        np.testing.assert_array_equal(out[i], mix(rows[i, 0], rows[i, 1:4], P2[i]))
    np.testing.assert_allclose(out, w, rtol=0, atol=1e-9)  # reachable: the speeds come back


def test_saturated_bits_mark_rotors_at_zero_or_full_speed():
    w_max = VP.rotor_speed_max
    assert saturated_bits(np.array([10.0, 20.0, 30.0, 5.0]), P) == 0
    assert saturated_bits(np.array([0.0, 20.0, w_max, 5.0]), P) == 0b0101  # bit k: rotor k + 1
    assert saturated_bits(np.array([10.0, -1e-12, 20.0, w_max + 1.0]), P) == 0b1010
    assert saturated_bits(np.array([0.0, 0.0, 0.0, 0.0]), P) == 0b1111
    assert saturated_bits(np.array([1e-12, np.nextafter(w_max, 0.0), 1.0, 1.0]), P) == 0


def test_mix_checked_flags_rotor_thrusts_beyond_the_range_with_a_relative_tolerance():
    """Saturated: some rotor thrust below -1e-9 f_max or above f_max (1 + 1e-9), f_max of the command's
    vehicle; w: what `mix` gives. Collective thrust alone puts a quarter on each rotor."""
    vehicles = np.array([1, 0, 1, 0, 1, 0, 0])
    thrust = np.array([4.0 * F_MAX2[1], 4.0 * F_MAX2[1] * (1 + 0.5e-9), 4.0 * F_MAX2[1] * (1 + 2e-9),
                       -4.0 * 0.5e-9 * F_MAX, -4.0 * 2e-9 * F_MAX2[1], 4.0 * F_MAX2[1], 10.0])
    torque = np.zeros((7, 3))
    torque[6] = (0.0, 0.0, 0.5)  # a yaw demand far beyond reach at 10 N: rotors 1, 2 below zero
    sat, w = mix_checked(thrust, torque, vehicles, P2, F_MAX2)
    assert F_MAX2[1] < F_MAX  # so command 5 (4 f_max of vehicle 1 on vehicle 0) is within range
    assert rotor_f(10.0, torque[6])[0] < 0.0
    np.testing.assert_array_equal(sat, [False, False, True, False, True, False, True])
    for j in range(7):
        np.testing.assert_array_equal(w[j], mix(thrust[j], torque[j], P2[vehicles[j]]))


@pytest.mark.parametrize("rotor", range(4))
def test_mix_checked_looks_at_every_rotor(rotor):
    """One rotor alone beyond the range (the others at 3 N), above f_max or below 0, past the tolerance
    or within it: only past it is the command saturated."""
    cases = [(F_MAX * (1 + 2e-9), True), (F_MAX * (1 + 0.5e-9), False), (-2e-9 * F_MAX, True),
             (-0.5e-9 * F_MAX, False), (F_MAX, False), (0.0, False)]
    wrenches = []
    for f_r, _ in cases:
        f = np.full(4, 3.0)
        f[rotor] = f_r
        wrenches.append(wrench_matrix() @ f)
    wrenches = np.array(wrenches)
    sat, _ = mix_checked(wrenches[:, 0], wrenches[:, 1:4], np.zeros(len(cases), dtype=np.int64), P[None, :],
                         np.array([F_MAX]))
    np.testing.assert_array_equal(sat, [s for _, s in cases])
