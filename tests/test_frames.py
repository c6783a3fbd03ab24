"""Frame conversions ENU/FLU <-> NED/FRD (mavlink_dialect.frames)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from numpy.typing import ArrayLike

from mavlink_dialect import frames as fr

PI = np.pi
T_W = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # world ENU -> NED
T_B = np.diag([1.0, -1.0, -1.0])  # body FLU -> FRD

Convert = Callable[[ArrayLike], np.ndarray]


def _random_euler(rng: np.random.Generator, n: int) -> np.ndarray:
    """Attitudes away from gimbal lock: pitch in (-pi/2, pi/2), roll and yaw anywhere."""
    return np.column_stack(
        [rng.uniform(-PI, PI, n), rng.uniform(-PI / 2 + 1e-3, PI / 2 - 1e-3, n), rng.uniform(-PI, PI, n)]
    )


def _angle_close(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.allclose(fr.wrap_pi(np.asarray(a) - np.asarray(b)), 0.0, atol=1e-12))


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def test_vector_values() -> None:
    np.testing.assert_array_equal(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(fr.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(fr.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(fr.frd_to_flu([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(fr.body_rates_flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(fr.euler_rates_enu_to_ned([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    # Same as the matrices used in the consistency test.
    v = np.array([0.3, -1.7, 2.9])
    np.testing.assert_array_equal(fr.enu_to_ned(v), T_W @ v)
    np.testing.assert_array_equal(fr.flu_to_frd(v), T_B @ v)


@pytest.mark.parametrize(
    ("forward", "back"),
    [
        (fr.enu_to_ned, fr.ned_to_enu),
        (fr.ned_to_enu, fr.enu_to_ned),
        (fr.flu_to_frd, fr.frd_to_flu),
        (fr.frd_to_flu, fr.flu_to_frd),
        (fr.body_rates_flu_to_frd, fr.body_rates_frd_to_flu),
        (fr.body_rates_frd_to_flu, fr.body_rates_flu_to_frd),
        (fr.euler_rates_enu_to_ned, fr.euler_rates_ned_to_enu),
        (fr.euler_rates_ned_to_enu, fr.euler_rates_enu_to_ned),
    ],
)
def test_vector_round_trips(forward: Convert, back: Convert) -> None:
    rng = np.random.default_rng(1)
    single = rng.normal(size=3)
    batch = rng.normal(size=(50, 3))
    np.testing.assert_array_equal(back(forward(single)), single)
    np.testing.assert_array_equal(back(forward(batch)), batch)
    out = forward(batch)
    assert out.shape == (50, 3) and out.dtype == np.float64
    # Row-wise on a batch equals one vector at a time.
    np.testing.assert_array_equal(out, np.array([forward(row) for row in batch]))
    # Pure: the input is not modified.
    copy = batch.copy()
    forward(batch)
    np.testing.assert_array_equal(batch, copy)


def test_rejects_wrong_shape() -> None:
    with pytest.raises(ValueError):
        fr.enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError):
        fr.euler_enu_to_ned(np.zeros((4, 2)))
    with pytest.raises(ValueError):  # longer is as wrong as shorter
        fr.flu_to_frd([1.0, 2.0, 3.0, 4.0])
    with pytest.raises(ValueError):
        fr.ned_to_enu(np.zeros((3, 5)))


def test_climbing_vehicle_has_falling_z_ned() -> None:
    vel_enu = np.array([1.0, 2.0, 3.0])  # climbing at 3 m/s while moving north-east
    vel_ned = fr.enu_to_ned(vel_enu)
    assert vel_ned[2] == -3.0
    p0_enu = np.array([5.0, -2.0, 10.0])
    p1_ned = fr.enu_to_ned(p0_enu + 0.1 * vel_enu)
    assert p1_ned[2] < fr.enu_to_ned(p0_enu)[2]
    np.testing.assert_allclose(vel_ned[:2], [2.0, 1.0])  # north = 2, east = 1


@pytest.mark.parametrize(
    ("yaw_enu", "yaw_ned"),
    [
        (PI / 2, 0.0),
        (0.0, PI / 2),
        (PI, -PI / 2),
        (-PI / 2, PI),
        (PI / 4, PI / 4),
        (-3 * PI / 4, -3 * PI / 4),
    ],
    ids=["north", "east", "west", "south", "north-east", "south-west"],
)
def test_heading(yaw_enu: float, yaw_ned: float) -> None:
    got = fr.euler_enu_to_ned([0.1, 0.2, yaw_enu])
    assert got[0] == 0.1 and got[1] == -0.2
    assert got[2] == pytest.approx(yaw_ned, abs=1e-15)
    assert fr.euler_ned_to_enu([0.0, 0.0, yaw_ned])[2] == pytest.approx(fr.wrap_pi(yaw_enu), abs=1e-15)


def test_euler_round_trips() -> None:
    rng = np.random.default_rng(2)
    for convert, inverse in (
        (fr.euler_enu_to_ned, fr.euler_ned_to_enu),
        (fr.euler_ned_to_enu, fr.euler_enu_to_ned),
    ):
        batch = _random_euler(rng, 200)
        back = inverse(convert(batch))
        np.testing.assert_allclose(back[:, :2], batch[:, :2], atol=0.0)
        assert _angle_close(back[:, 2], batch[:, 2])
        single = inverse(convert(batch[0]))
        assert single.shape == (3,) and _angle_close(single, batch[0])
        # Yaw always comes out wrapped.
        assert np.all((convert(batch)[:, 2] > -PI) & (convert(batch)[:, 2] <= PI))


def test_rotation_matrix_is_zyx() -> None:
    rng = np.random.default_rng(3)
    for roll, pitch, yaw in _random_euler(rng, 20):
        R = fr.rotation_body_to_world(roll, pitch, yaw)
        assert R.shape == (3, 3)
        np.testing.assert_allclose(R, _rz(yaw) @ _ry(pitch) @ _rx(roll), atol=1e-14)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0)
    # Yaw pi/2 about z: body x (forward) points along world y.
    np.testing.assert_allclose(
        fr.rotation_body_to_world(0.0, 0.0, PI / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15
    )
    # Batched angles give a stack of matrices.
    e = _random_euler(rng, 5)
    stack = fr.rotation_body_to_world(e[:, 0], e[:, 1], e[:, 2])
    assert stack.shape == (5, 3, 3)
    for i in range(5):
        np.testing.assert_array_equal(stack[i], fr.rotation_body_to_world(*e[i]))


def test_euler_conversion_matches_frame_change_of_rotation() -> None:
    # R_ned_frd = T_w R_enu_flu T_b: the converted angles must describe the same physical attitude.
    rng = np.random.default_rng(4)
    euler_enu = _random_euler(rng, 200)
    euler_ned = fr.euler_enu_to_ned(euler_enu)
    for e_enu, e_ned in zip(euler_enu, euler_ned, strict=True):
        expected = T_W @ fr.rotation_body_to_world(*e_enu) @ T_B
        np.testing.assert_allclose(fr.rotation_body_to_world(*e_ned), expected, atol=1e-12)
        # And the other way round.
        back = fr.euler_ned_to_enu(e_ned)
        np.testing.assert_allclose(
            fr.rotation_body_to_world(*back), T_W @ fr.rotation_body_to_world(*e_ned) @ T_B, atol=1e-12
        )


def _skew_to_vec(S: np.ndarray) -> np.ndarray:
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def test_rates_match_finite_differences() -> None:
    # A smooth attitude trajectory in ENU/FLU; differentiate its NED/FRD counterpart numerically.
    t0, h = 0.3, 1e-6
    a0, w, acc = np.array([0.2, -0.4, 2.9]), np.array([0.7, -1.1, 0.9]), np.array([0.3, 0.5, -0.8])

    def euler_enu(t: float) -> np.ndarray:
        return a0 + w * t + 0.5 * acc * t**2

    def euler_ned(t: float) -> np.ndarray:
        return fr.euler_enu_to_ned(euler_enu(t))

    # Euler rates and accelerations; wrap_pi of the differences guards against a yaw wrap near t0.
    rate_ned = fr.wrap_pi(euler_ned(t0 + h) - euler_ned(t0 - h)) / (2 * h)
    np.testing.assert_allclose(rate_ned, fr.euler_rates_enu_to_ned(w + acc * t0), atol=1e-6)
    hh = 1e-4
    second = fr.wrap_pi(euler_ned(t0 + hh) - euler_ned(t0)) - fr.wrap_pi(euler_ned(t0) - euler_ned(t0 - hh))
    np.testing.assert_allclose(second / hh**2, fr.euler_rates_enu_to_ned(acc), atol=1e-4)

    # Body rates: R^T dR/dt = [omega]x in each convention.
    def rot_enu(t: float) -> np.ndarray:
        return fr.rotation_body_to_world(*euler_enu(t))

    def rot_ned(t: float) -> np.ndarray:
        return fr.rotation_body_to_world(*euler_ned(t))

    omega_flu = _skew_to_vec(rot_enu(t0).T @ (rot_enu(t0 + h) - rot_enu(t0 - h)) / (2 * h))
    omega_frd = _skew_to_vec(rot_ned(t0).T @ (rot_ned(t0 + h) - rot_ned(t0 - h)) / (2 * h))
    np.testing.assert_allclose(fr.body_rates_flu_to_frd(omega_flu), omega_frd, atol=1e-6)
    np.testing.assert_allclose(fr.body_rates_frd_to_flu(omega_frd), omega_flu, atol=1e-6)


def test_wrap_pi_edge_cases() -> None:
    assert fr.wrap_pi(PI) == PI
    assert fr.wrap_pi(-PI) == PI
    assert fr.wrap_pi(3 * PI) == PI
    assert fr.wrap_pi(-3 * PI) == PI
    assert fr.wrap_pi(0.0) == 0.0
    assert fr.wrap_pi(2 * PI) == pytest.approx(0.0, abs=1e-15)
    assert fr.wrap_pi(PI / 2) == PI / 2
    assert fr.wrap_pi(-PI / 2) == -PI / 2
    assert fr.wrap_pi(1.5 * PI) == pytest.approx(-PI / 2)
    just_above = np.nextafter(PI, np.inf)
    assert -PI < fr.wrap_pi(just_above) < -PI + 1e-12
    assert fr.wrap_pi(np.nextafter(-PI, np.inf)) == np.nextafter(-PI, np.inf)


def test_wrap_pi_arrays() -> None:
    rng = np.random.default_rng(5)
    a = np.concatenate([rng.uniform(-50, 50, 10_000), [PI, -PI, 3 * PI, -3 * PI, 0.0]])
    r = fr.wrap_pi(a)
    assert r.shape == a.shape
    assert np.all((r > -PI) & (r <= PI))
    k = (a - r) / (2 * PI)
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)
    np.testing.assert_array_equal(fr.wrap_pi(r), r)  # idempotent
    np.testing.assert_array_equal(fr.wrap_pi(a.reshape(-1, 5)), r.reshape(-1, 5))


# --- geodetic <-> local: PX4's azimuthal equidistant projection on a sphere -------------------------
# Its definition: the local point (n, e) is the geodetic point at great-circle distance hypot(n, e)
# from the origin, at the bearing atan2(e, n) (clockwise from north). The references below are the
# haversine distance and the initial course on the sphere, not the module's formulas.

ORIGINS = [fr.GeoOrigin(47.397742, 8.545594, 488.0), fr.GeoOrigin(-33.9, 151.2, 3.0), fr.GeoOrigin(0.0, -179.9, 0.0),
           fr.GeoOrigin(70.0, 20.0, -10.0),
           fr.GeoOrigin(-12.0, 45.0, 100.0)]  # here sin^2 + cos^2 of the latitude rounds to 1 + 2^-52


def _distance_and_bearing(origin: fr.GeoOrigin, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    lat0, lat = np.radians(origin.lat_deg), np.radians(lat_deg)
    dlon = np.radians(lon_deg - origin.lon_deg)
    hav = np.sin((lat - lat0) / 2) ** 2 + np.cos(lat0) * np.cos(lat) * np.sin(dlon / 2) ** 2
    dist = 2.0 * fr.EARTH_RADIUS_M * np.arcsin(np.sqrt(hav))
    bearing = np.arctan2(np.sin(dlon) * np.cos(lat),
                         np.cos(lat0) * np.sin(lat) - np.sin(lat0) * np.cos(lat) * np.cos(dlon))
    return float(dist), float(bearing)


@pytest.mark.parametrize("origin", ORIGINS)
def test_ned_to_geodetic_keeps_distance_and_bearing_from_the_origin(origin: fr.GeoOrigin) -> None:
    rng = np.random.default_rng(11)
    for r in (1.0, 850.0, 2.0e4, 3.0e6, 1.2e7):  # a metre to beyond a quarter of the way round
        n, e = r * np.array([np.cos(b := rng.uniform(-PI, PI)), np.sin(b)])
        d = rng.uniform(-100.0, 100.0)
        lat, lon, alt = fr.ned_to_geodetic([n, e, d], origin)
        dist, bearing = _distance_and_bearing(origin, lat, lon)
        assert dist == pytest.approx(r, rel=1e-9, abs=1e-6)
        assert float(fr.wrap_pi(bearing - b)) == pytest.approx(0.0, abs=1e-8)
        assert alt == origin.alt_amsl_m - d  # down is below the origin's altitude


@pytest.mark.parametrize("origin", ORIGINS)
def test_geodetic_to_ned_keeps_distance_and_bearing_from_the_origin(origin: fr.GeoOrigin) -> None:
    rng = np.random.default_rng(12)
    for span in (1e-5, 0.01, 1.0, 60.0, 110.0):  # degrees of latitude and longitude
        lat = float(np.clip(origin.lat_deg + rng.uniform(-span, span), -89.0, 89.0))
        lon = origin.lon_deg + rng.uniform(-span, span)
        alt = rng.uniform(-50.0, 500.0)
        n, e, d = fr.geodetic_to_ned(lat, lon, alt, origin)
        dist, bearing = _distance_and_bearing(origin, lat, lon)
        assert float(np.hypot(n, e)) == pytest.approx(dist, rel=1e-9, abs=1e-6)
        assert float(fr.wrap_pi(np.arctan2(e, n) - bearing)) == pytest.approx(0.0, abs=1e-7)
        assert d == pytest.approx(origin.alt_amsl_m - alt, abs=1e-12)
        np.testing.assert_allclose(fr.ned_to_geodetic([n, e, d], origin), (lat, lon, alt), rtol=0, atol=1e-9)


@pytest.mark.parametrize("origin", ORIGINS)
def test_the_origin_is_local_zero(origin: fr.GeoOrigin) -> None:
    np.testing.assert_array_equal(fr.geodetic_to_ned(origin.lat_deg, origin.lon_deg, origin.alt_amsl_m + 5.0, origin),
                                  [0.0, 0.0, -5.0])
    assert fr.ned_to_geodetic([0.0, 0.0, -5.0], origin) == (origin.lat_deg, origin.lon_deg, origin.alt_amsl_m + 5.0)


@pytest.mark.parametrize("origin", ORIGINS)
def test_a_centimetre_from_the_origin(origin: fr.GeoOrigin) -> None:
    """So close that the central angle's cosine rounds to 1 (c = 0): still the right distance."""
    lat = origin.lat_deg + np.degrees(0.01 / fr.EARTH_RADIUS_M)
    n, e, d = fr.geodetic_to_ned(lat, origin.lon_deg, origin.alt_amsl_m, origin)
    assert (n, e, d) == pytest.approx((0.01, 0.0, 0.0), abs=1e-9)


def test_wrap_pi_folds_the_rounding_spill_at_odd_multiples_of_pi() -> None:
    """Near (2k + 1) pi, x - 2 pi rint(x / 2 pi) can round to just past pi or to -pi: both fold inside."""
    odd = (2 * np.arange(-3000, 3000) + 1) * PI
    x = np.concatenate([odd, np.nextafter(odd, np.inf), np.nextafter(odd, -np.inf)])
    r = fr.wrap_pi(x)
    assert np.all((r > -PI) & (r <= PI))
    k = (x - r) / (2 * PI)
    np.testing.assert_allclose(k, np.round(k), rtol=0, atol=1e-9)


@pytest.mark.parametrize(("axes", "convert", "euler"), [
    (fr.WORLD_ENU_NED, fr.enu_to_ned, False), (fr.BODY_FLU_FRD, fr.flu_to_frd, False),
    (fr.EULER_ENU_NED, fr.euler_enu_to_ned, True)])
def test_column_map_and_convert_component_are_the_conversions_to_the_bit(axes, convert, euler) -> None:
    """A kernel's conversion of a 3-vector stored from column `first` of a row: per output component
    (first + index, sign, wrapped only for an Euler yaw), each converted by convert_component."""
    first = 5
    cols = fr.column_map(axes, first, euler)
    assert cols == [(first + i, s, euler and k == 2) for k, (i, s) in enumerate(zip(*axes, strict=True))]
    rng = np.random.default_rng(13)
    for _ in range(200):
        row = rng.uniform(-2 * PI, 2 * PI, 12)
        got = [fr.convert_component(row[c], s, w) for c, s, w in cols]
        np.testing.assert_array_equal(got, convert(row[first:first + 3]))


def test_column_map_wraps_nothing_unless_asked() -> None:
    assert fr.column_map(fr.EULER_ENU_NED, 6) == [(6, 1.0, False), (7, -1.0, False), (8, -1.0, False)]
    assert fr.column_map(fr.EULER_ENU_NED, 6, euler=True) == [(6, 1.0, False), (7, -1.0, False), (8, -1.0, True)]
    assert fr.column_map(fr.WORLD_ENU_NED, 0) == [(1, 1.0, False), (0, 1.0, False), (2, -1.0, False)]


def test_the_sphere_is_px4s() -> None:
    """PX4's CONSTANTS_RADIUS_OF_EARTH, 6371000 m: a degree of arc is 6371000 pi / 180 m, both ways."""
    origin = fr.GeoOrigin(0.0, 30.0, 0.0)
    degree = 6371000.0 * PI / 180.0
    np.testing.assert_allclose(fr.geodetic_to_ned(1.0, 30.0, 0.0, origin), [degree, 0.0, 0.0], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(fr.geodetic_to_ned(0.0, 29.0, 0.0, origin), [0.0, -degree, 0.0], rtol=1e-12,
                               atol=1e-9)
    np.testing.assert_allclose(fr.ned_to_geodetic([degree, 0.0, 0.0], origin), (1.0, 30.0, 0.0), rtol=0, atol=1e-12)
