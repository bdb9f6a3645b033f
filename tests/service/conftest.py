import base64
import io
import re
import socket
import threading
import time

import numpy as np
import pytest
import uvicorn
from PIL import Image

from model_core import ModelConfig, build_model, save_checkpoint
from service.app import create_app
from service.client import Client
from service.runner import ModelRunner
from service.server import uvicorn_config
from service.settings import Settings


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ck") / "test"
    save_checkpoint(build_model(ModelConfig.from_name("test"), seed=2), path, card={"name": "service-test"})
    return path


def free_port() -> int:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    return port


class LiveServer:
    """A real uvicorn server on 127.0.0.1 in a thread."""

    def __init__(self, app, settings: Settings) -> None:
        self.app = app
        self.port = free_port()
        config = uvicorn_config(app, settings, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.server.install_signal_handlers = lambda: None
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self, wait_ready: bool = True) -> "LiveServer":
        self.thread.start()
        deadline = time.time() + 60
        while not self.server.started:
            if time.time() > deadline:
                raise RuntimeError("server did not start")
            time.sleep(0.01)
        if wait_ready:
            with Client(self.url) as c:
                while not c.ready():
                    if time.time() > deadline:
                        raise RuntimeError("server did not become ready")
                    time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


def start_server(checkpoint, runner_cls=ModelRunner, wait_ready=True, **settings):
    s = Settings(checkpoint=checkpoint, dtype="fp32", **settings)
    runner = runner_cls(str(checkpoint), "cpu", "fp32", s.max_pass_rows)
    return LiveServer(create_app(s, runner), s).start(wait_ready)


@pytest.fixture(scope="module")
def server(checkpoint):
    srv = start_server(
        checkpoint,
        max_batch_size=8,
        max_wait_ms=5,
        max_scenes=4,
        max_counterfactuals=6,
        max_body_bytes=200_000,
        max_image_pixels=100_000,
    )
    yield srv
    srv.stop()


@pytest.fixture()
def client(server):
    with Client(server.url) as c:
        yield c


def png_b64(img: np.ndarray, fmt: str = "PNG") -> str:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt)
    return base64.b64encode(buf.getvalue()).decode()


def scene_body(cfg: ModelConfig, seed: int = 0, pixels: bool = False, fmt: str = "PNG") -> dict:
    rng = np.random.default_rng(seed)
    ego = {"velocity": [10.0, 0.0], "acceleration": [0.1, 0.0], "yaw_rate": 0.0}
    if pixels:
        frames = [
            png_b64(rng.integers(0, 256, (cfg.image_height, cfg.image_width, 3), dtype=np.uint8), fmt)
            for _ in range(cfg.n_context_frames)
        ]
        return {"frames": frames, "ego": ego, "command": "straight"}
    tokens = rng.integers(0, cfg.codebook_size, (cfg.n_context_frames, cfg.tokens_per_frame)).tolist()
    return {"frame_tokens": tokens, "ego": ego, "command": "left"}


def weights_metric(text: str) -> float:
    """``dwam_model_weights_bytes`` of a /metrics exposition: the weights the serving process holds."""
    return float(re.search(r"^dwam_model_weights_bytes (\S+)$", text, re.M).group(1))
