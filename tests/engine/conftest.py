"""Scenario helpers for the run tests."""

from __future__ import annotations

import dataclasses

import pytest

from engine.scenario import FaultConfig, Scenario, load_scenario


@pytest.fixture(scope="session")
def default_scenario() -> Scenario:
    return load_scenario(None)[0]


def shortened(sc: Scenario, duration_s: float, **changes) -> Scenario:
    return dataclasses.replace(sc, duration_s=duration_s, **changes)


def with_fault(sc: Scenario, leg: int, time_s: float) -> Scenario:
    return dataclasses.replace(sc, fault=FaultConfig(leg=leg, time_s=time_s))
