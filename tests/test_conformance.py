"""The conformance checks of tests/conformance.py against every simulator class and backend."""

from __future__ import annotations

import pytest

from aope_sim_node.sim.orders import OrderSet
from tests.conformance import FACTORIES, check_bad_seeds, check_call_order, check_seeding

CHECKS = [check_call_order, check_seeding, check_bad_seeds]


@pytest.mark.parametrize("driver", FACTORIES)
@pytest.mark.parametrize("check", CHECKS, ids=[check.__name__ for check in CHECKS])
def test_conformance(check, driver: str, lm: OrderSet) -> None:
    check(FACTORIES[driver], lm)
