"""Shared test options: hardware tests run only against a named robot host or tracker port."""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--robot-host", default=None, help="IP of a real UR controller (hardware tests)")
    parser.addoption("--tracker-port", default=None, help="serial port or URL of a real tracker")


@pytest.fixture
def robot_host(request: pytest.FixtureRequest) -> str:
    host = request.config.getoption("--robot-host")
    if not host:
        pytest.skip("needs --robot-host")
    return host


@pytest.fixture
def tracker_port(request: pytest.FixtureRequest) -> str:
    port = request.config.getoption("--tracker-port")
    if not port:
        pytest.skip("needs --tracker-port")
    return port
