"""``dwam drive``'s client (``training.drive.ServiceDriver``) against a real server: the requests the
project's own closed loop sends are never refused, wherever the car (here a random model) goes."""

import numpy as np
import pytest

from model_core import ModelConfig, build_model, save_checkpoint
from service.client import Client
from tests.service.conftest import start_server

pytest.importorskip("highway_env")

from training.drive import ServiceDriver  # noqa: E402
from training.log_format import ego_motion  # noqa: E402
from training.sim import driver as sim_driver  # noqa: E402
from training.sim.env import SCENARIOS  # noqa: E402

CFG = ModelConfig.from_name("test")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    path = tmp_path_factory.mktemp("ck") / "drive"
    save_checkpoint(build_model(CFG, seed=3), path, card={"name": "drive-test"})
    srv = start_server(path, max_batch_size=1)
    yield srv
    srv.stop()


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_the_closed_loop_client_is_never_refused(server, scenario):
    """Every plan a 5 s episode of each scenario asks, two seeds each (a model of random weights
    at the wheel, swerving as no expert does), is answered 200: the ego motion the client
    estimates stays within the documented ranges (an ``APIError`` on any 4xx fails the test)."""
    with Client(server.url) as client:
        model = client.model()
        drivers = []

        def make_driver(env, route):
            drivers.append(ServiceDriver(client, model, route, {"rounds": 1, "seed": 0}))
            return drivers[-1]

        for seed in (3, 11):
            sim_driver.drive(None, scenario, seed, "service", 5.0, make_driver=make_driver, cfg=CFG)
    assert all(len(d.latency_ms) >= 2 for d in drivers), [len(d.latency_ms) for d in drivers]


def test_ego_motion_is_clipped_to_the_documented_ranges():
    """A swerve whose second difference is far past the range comes out at its edge."""
    xy = np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 1.0]])  # 10 m/s sideways in one 0.1 s step
    vel, acc, yaw = ego_motion(xy, np.array([0.0, 0.0]))
    assert np.abs(acc).max() == 15.0 and abs(yaw) <= 3.0 and np.abs(vel).max() <= 70.0
