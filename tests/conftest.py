"""Fixtures shared by the test modules. Helpers that are not fixtures live in helper modules
(tests/plant_wire_helpers.py, tests/sitl_helpers.py, tests/zenoh_helpers.py, tests/frame_reference.py,
tests/reference_runs.py): no test module imports from another."""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from tests.zenoh_helpers import SessionPair

# Plain asserts in the helper modules report their operands, as a test module's own do.
pytest.register_assert_rewrite("tests.plant_wire_helpers", "tests.sitl_helpers", "tests.zenoh_helpers")


@pytest.fixture(scope="module")
def zenoh_pair() -> Iterator[SessionPair]:
    """Two Zenoh sessions of this process over loopback, shared by a module's tests: `a` listens on
    the endpoint (the third item), `b` connects to it; yielded once they met, closed after."""
    from tests.zenoh_helpers import session_pair

    with session_pair() as pair:
        yield pair


@pytest.fixture()
def fresh_zenoh_pair() -> Iterator[SessionPair]:
    """The same, opened for one test only."""
    from tests.zenoh_helpers import session_pair

    with session_pair() as pair:
        yield pair
