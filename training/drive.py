"""``dwam drive``: the model drives highway-env closed loop through the HTTP API of a running
server, as a user's own simulator would call it.

    dwam drive --url http://127.0.0.1:8000 --scenario highway-dense --seed 0 --out drive.gif

The closed loop of ``training.sim.driver.drive`` (the expert drives the first second while the
context frames fill; then a plan every 0.5 s, followed by the project's pure-pursuit and speed
controller), with each plan asked of ``POST /v1/plan`` from the last three camera frames as PNG,
the ego motion and the route's command (``ServiceDriver.body``: the request a highway-env user
sends). Writes an animated GIF of the camera with each plan drawn on it, and prints a summary:
collision, off-road, progress, mean speed, and the requests' latency. Needs the ``train`` extra.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from model_core import ModelConfig
from service.answer_pictures import plan_picture
from service.client import APIError, Client
from service.frame_codec import encode_png

from .sim.driver import SceneDriver, drive


def served_config(model: dict) -> ModelConfig:
    """The model config a server reports (``/v1/model``), read as this build's: a server of an
    older format version (none reported: 1) gets the fields added since."""
    return ModelConfig.from_dict(ModelConfig.upgrade(model["config"], model.get("config_version", 1)))


class ServiceDriver(SceneDriver):
    """Plans asked of a running server; keeps each plan's picture for the GIF."""

    def __init__(self, client: Client, model: dict, route: list, options: dict) -> None:
        self.model_config = model["config"]
        super().__init__(served_config(model), route)
        self.client, self.options = client, options
        self.latency_ms: list[float] = []
        self.pictures: list = []

    def body(self, road, vehicle) -> dict:
        """The ``/v1/plan`` request for the car now."""
        velocity, acceleration, yaw_rate, command = self.motion(road, vehicle)
        return {
            "scene": {
                "frames": [encode_png(f) for f in self.frames],
                "ego": {
                    "velocity": [float(v) for v in velocity],
                    "acceleration": [float(v) for v in acceleration],
                    "yaw_rate": float(yaw_rate),
                },
                "command": command,
            },
            "options": self.options,
        }

    def plan(self, road, vehicle) -> np.ndarray:
        t = time.perf_counter()
        answer = self.client.plan(self.body(road, vehicle))
        self.latency_ms.append((time.perf_counter() - t) * 1e3)
        self.pictures.append(plan_picture(self.frames[-1], answer, self.model_config))
        return np.asarray(answer["results"][0]["samples"][0]["poses"])


def run(args) -> int:
    """Drive one episode through the server; the GIF and the summary."""
    warnings.filterwarnings("ignore", message=".*is out of date", category=DeprecationWarning)  # gymnasium's
    if not args.out.endswith(".gif"):
        print("dwam drive: --out must name a .gif", file=sys.stderr)
        return 2
    with Client(args.url, api_key=args.api_key) as client:
        model = client.model()
        options = {"rounds": args.rounds, "seed": args.seed}
        drivers: list[ServiceDriver] = []

        def make_driver(env, route):
            drivers.append(ServiceDriver(client, model, route, options))
            return drivers[-1]

        steps = int(args.seconds / 0.1)
        with tqdm(total=steps, desc=f"{args.scenario} seed {args.seed}", unit="step", leave=False) as bar:
            try:
                out = drive(
                    None,
                    args.scenario,
                    args.seed,
                    "service",
                    args.seconds,
                    observer=lambda env, step, frame: bar.update(1),
                    make_driver=make_driver,
                    cfg=served_config(model),
                )
            except APIError as e:
                print(f"dwam drive: {args.url}: {e}", file=sys.stderr)
                return 2
    (driver,) = drivers
    if driver.pictures:
        first, *rest = driver.pictures
        first.save(args.out, save_all=True, append_images=rest, duration=500, loop=0)
    lat = np.asarray(driver.latency_ms)
    summary = {
        "scenario": args.scenario,
        "seed": args.seed,
        "model": model["name"],
        **out,
        "requests": len(lat),
        "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
        "latency_p95_ms": float(np.percentile(lat, 95)) if len(lat) else None,
        "gif": args.out,
    }
    print(
        f"{args.scenario} seed {args.seed}: {'COLLISION' if out['collision'] else 'no collision'}, "
        f"{'left the road' if out['offroad'] else 'stayed on the road'}, {out['progress_m']:.0f} m in "
        f"{out['seconds']:.1f} s at {out['mean_speed']:.1f} m/s; {len(lat)} plans, "
        f"p50 {summary['latency_p50_ms'] or 0:.0f} ms, p95 {summary['latency_p95_ms'] or 0:.0f} ms; wrote {args.out}"
    )
    if args.summary:
        Path(args.summary).write_text(json.dumps(summary, indent=1))
    return 0
