"""The DDS environment the node tests share: one domain per pytest worker for bev_node's
nodes and listeners (tests.domains), set for a module's tests and restored after."""

import pytest

from tests.helpers.node import ros_environment


@pytest.fixture(scope="module")
def ros_env():
    with ros_environment("bev_node") as env:
        yield env
