import pytest

from helpers import make_recording


@pytest.fixture
def recording():
    return make_recording()


def pytest_addoption(parser):
    parser.addoption("--device-port", default=None,
                     help="run tests/device against a real Razor M0 on this port instead of the emulator")
