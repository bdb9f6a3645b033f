"""``dwam``: serve, one-shot plan/imagine/surprise on a scene file, load test, make a checkpoint.

    dwam serve [--host 127.0.0.1] [--port 8000] [--checkpoint DIR] ...
    dwam plan scene.json [--out answer.json] [--png plan.png]
    dwam imagine scene.json [--out answer.json] [--png strip.png]
    dwam surprise scene.json [--out answer.json]
    dwam loadtest --url http://127.0.0.1:8000 --concurrency 8 --duration 30
    dwam make-checkpoint --out checkpoints/default [--preset tiny] [--seed 0]

A scene file holds a request body of the matching route (see /docs); it is validated by the
same schemas and run through the same conversion code as the HTTP API, without a server.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from pathlib import Path

import numpy as np


def _settings(args):
    from .settings import Settings

    overrides = {
        k: v
        for k, v in {
            "host": args.host,
            "port": args.port,
            "checkpoint": args.checkpoint,
            "device": args.device,
            "dtype": args.dtype,
            "max_batch_size": args.max_batch_size,
            "max_wait_ms": args.max_wait_ms,
            "queue_size": args.queue_size,
            "api_key": args.api_key,
        }.items()
        if v is not None
    }
    if args.no_batching:
        overrides["batching"] = False
    return Settings(**overrides)


def serve(args) -> int:
    from pydantic import ValidationError

    from model_core.checkpoint import CheckpointError, read_config, verify_manifest

    from .app import create_app
    from .server import DrainingServer, uvicorn_config

    try:
        settings = _settings(args)
    except ValidationError as e:
        print(f"dwam serve: {e.errors()[0]['msg']}", file=sys.stderr)
        return 2
    try:  # fail fast on a bad checkpoint, before binding the port
        verify_manifest(Path(settings.checkpoint))
        read_config(settings.checkpoint)
    except CheckpointError as e:
        hint = " (run `make checkpoint` to generate the default)" if "default" in str(settings.checkpoint) else ""
        print(f"dwam serve: {e}{hint}", file=sys.stderr)
        return 2
    if args.ray:
        try:
            from .ray.launch import serve_on_ray
        except ImportError:
            print("dwam serve --ray: Ray Serve is not installed (pip install -e '.[ray]')", file=sys.stderr)
            return 2
        return serve_on_ray(settings, args.replicas, args.threads_per_replica)
    app = create_app(settings)
    DrainingServer(uvicorn_config(app, settings, log_level=args.log_level), app.state.svc).run()
    return 0


def _load_engine(args):
    from model_core import load_checkpoint

    from .settings import DEFAULT_CHECKPOINT

    return load_checkpoint(
        args.checkpoint or DEFAULT_CHECKPOINT, device=args.device or "cpu", dtype=args.dtype or "auto"
    )


def _read_body(path: str, schema):
    from pydantic import ValidationError

    try:
        return schema.model_validate_json(Path(path).read_text())
    except ValidationError as e:
        for err in e.errors()[:5]:
            loc = ".".join(str(x) for x in err["loc"])
            print(f"{path}: {loc}: {err['msg']}", file=sys.stderr)
        raise SystemExit(2) from None


def _write(args, body: dict) -> None:
    text = json.dumps(body, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    else:
        print(text)


def _current_frame(engine, scene) -> np.ndarray:
    if scene.frames is not None:
        frame = scene.frames[-1]
        cfg = engine.cfg
        if frame.shape[:2] != (cfg.image_height, cfg.image_width):
            from PIL import Image

            frame = np.asarray(Image.fromarray(frame).resize((cfg.image_width, cfg.image_height)))
        return frame
    return engine.decode_frames(np.asarray(scene.frame_tokens)[-1:])[0]


def draw_plan_png(engine, scene, results: list, path: str) -> None:
    """Each sampled trajectory drawn on the current frame (bird's-eye camera geometry of the config)."""
    from PIL import Image, ImageDraw

    cfg = engine.cfg
    img = Image.fromarray(_current_frame(engine, scene)).resize((cfg.image_width * 2, cfg.image_height * 2))
    draw = ImageDraw.Draw(img)
    col0, row0 = cfg.camera_ego_px
    ppm = cfg.camera_px_per_m
    colours = [(255, 64, 64), (64, 160, 255), (255, 200, 0), (0, 220, 120)]
    for k, s in enumerate(results[0].samples):
        pts = [(2 * (col0 + x * ppm), 2 * (row0 - y * ppm)) for x, y, _ in [(0.0, 0.0, 0.0), *s.poses.tolist()]]
        draw.line(pts, fill=colours[k % len(colours)], width=2)
        for p in pts[5::5]:
            draw.ellipse([p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2], fill=colours[k % len(colours)])
    img.save(path)


def one_shot(args) -> int:
    from model_core import InputError

    from . import convert
    from .schemas import ImagineRequest, PlanRequest, SurpriseRequest

    engine = _load_engine(args)
    max_px = 1 << 24
    try:
        if args.command == "plan":
            body = _read_body(args.scene, PlanRequest)
            scenes = [convert.to_scene(s, f"scenes[{i}]", engine, max_px) for i, s in enumerate(body.all_scenes())]
            res = engine.plan(scenes, convert.checked_plan_options(body.options, body.include, "options", engine))
            _write(
                args,
                {
                    "model": {"name": engine.name, "checkpoint": engine.checkpoint_id},
                    "results": [convert.plan_result_out(engine, r, body.include) for r in res],
                },
            )
            if args.png:
                draw_plan_png(engine, scenes[0], res, args.png)
        elif args.command == "imagine":
            body = _read_body(args.scene, ImagineRequest)
            scene = convert.to_scene(body.scene, "scene", engine, max_px)
            (r,) = engine.imagine([scene], [convert.to_actions(body.actions)], convert.edit_options(body.options))
            _write(args, convert.imagine_out(engine, r, body.return_frames, body.return_tokens))
            if args.png:
                from PIL import Image

                Image.fromarray(np.concatenate(list(r.frames), axis=1)).save(args.png)
        else:
            body = _read_body(args.scene, SurpriseRequest)
            scene = convert.to_scene(body.scene, "scene", engine, max_px)
            cfs = convert.counterfactual_list(
                body.counterfactuals, body.lateral_offsets, "counterfactuals", engine, scene
            )
            (r,) = engine.surprise(
                [scene],
                [convert.to_actions(body.factual)],
                [cfs],
                convert.edit_options(body.options),
                pixel_l1=body.pixel_l1,
            )
            _write(args, convert.surprise_out(engine, r, len(body.counterfactuals), list(body.lateral_offsets)))
    except (InputError, convert.FieldError) as e:
        print(f"{args.scene}: {e}", file=sys.stderr)
        return 2
    return 0


def make_checkpoint(args) -> int:
    import torch

    from model_core import ModelConfig, build_model, save_checkpoint

    cfg = ModelConfig.from_name(args.preset)
    model = build_model(cfg, seed=args.seed)
    card = {
        "name": f"discrete-wam-{args.preset}-untrained",
        "trained": False,
        "description": "random weights from a fixed seed, generated by `dwam make-checkpoint`; it exercises "
        "the whole service but does not drive",
        "seed": args.seed,
    }
    save_checkpoint(model, args.out, dtype=torch.bfloat16, card=card)
    print(f"wrote {args.out} ({args.preset}, seed {args.seed})")
    return 0


def example_scene(args) -> int:
    """Write a plan request body with a synthetic scene, for trying the CLI and the API."""
    from model_core.checkpoint import read_config

    from .images import encode_png
    from .settings import DEFAULT_CHECKPOINT

    cfg, _ = read_config(args.checkpoint or DEFAULT_CHECKPOINT)
    frames = []
    for k in range(cfg.n_context_frames):
        img = np.full((cfg.image_height, cfg.image_width, 3), 90, np.uint8)  # asphalt
        for lane in range(-2, 3):  # lane markings every 4 m, moving with the ego
            row = int(cfg.camera_ego_px[1] - (lane * 4 + 2) * cfg.camera_px_per_m)
            if 0 <= row < cfg.image_height:
                img[row, (np.arange(cfg.image_width) + 3 * k) % 16 < 8] = 230
        frames.append(encode_png(img))
    body = {
        "scene": {
            "frames": frames,
            "ego": {"velocity": [12.0, 0.0], "acceleration": [0.0, 0.0]},
            "command": "straight",
        },
        "options": {"rounds": 3},
    }
    Path(args.out).write_text(json.dumps(body))
    print(f"wrote {args.out}")
    return 0


def loadtest(args) -> int:
    from .loadtest import main as run

    return asyncio.run(run(args))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dwam", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)

    def model_flags(p):
        p.add_argument("--checkpoint", default=None, help="checkpoint directory (default: checkpoints/default)")
        p.add_argument("--device", default=None)
        p.add_argument("--dtype", default=None, choices=["auto", "bf16", "fp32"])

    s = sub.add_parser("serve", help="serve the HTTP API")
    model_flags(s)
    s.add_argument("--host", default=None)
    s.add_argument("--port", type=int, default=None)
    s.add_argument("--max-batch-size", type=int, default=None)
    s.add_argument("--max-wait-ms", type=float, default=None)
    s.add_argument("--queue-size", type=int, default=None)
    s.add_argument("--no-batching", action="store_true")
    s.add_argument("--api-key", default=None, help="require this key (or set DWAM_API_KEY)")
    s.add_argument("--log-level", default="info")
    s.add_argument("--ray", action="store_true", help="serve on a local Ray Serve instance (the ray extra)")
    s.add_argument("--replicas", type=int, default=1, help="with --ray: model replicas")
    s.add_argument("--threads-per-replica", type=int, default=None, help="with --ray: torch threads per replica")
    for name in ("plan", "imagine", "surprise"):
        p = sub.add_parser(name, help=f"one-shot {name} on a request file, without a server")
        model_flags(p)
        p.add_argument("scene", help="JSON file with a request body for /v1/" + name)
        p.add_argument("--out", default=None, help="write the answer here (default: stdout)")
        if name != "surprise":
            p.add_argument("--png", default=None, help="also draw the answer as a PNG")
    m = sub.add_parser("make-checkpoint", help="write a random-weight checkpoint from a fixed seed")
    m.add_argument("--out", required=True)
    m.add_argument("--preset", default="tiny")
    m.add_argument("--seed", type=int, default=0)
    e = sub.add_parser("example-scene", help="write a synthetic plan request body")
    e.add_argument("--out", default="scene.json")
    e.add_argument("--checkpoint", default=None)
    lt = sub.add_parser("loadtest", help="closed- or open-loop load against a running server")
    from .loadtest import add_arguments

    add_arguments(lt)
    ap.add_argument("--debug", action="store_true", help="full tracebacks instead of one-line errors")
    for p in sub.choices.values():  # after the command too: dwam serve --debug
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    handlers = {
        "serve": serve,
        "plan": one_shot,
        "imagine": one_shot,
        "surprise": one_shot,
        "make-checkpoint": make_checkpoint,
        "example-scene": example_scene,
        "loadtest": loadtest,
    }
    try:
        return handlers[args.command](args)
    except Exception as e:  # noqa: BLE001 - one line for the user; --debug for the traceback
        if args.debug:
            raise
        from model_core import CheckpointError

        what = str(e) if isinstance(e, CheckpointError) else f"{type(e).__name__}: {e}"
        print(f"dwam {args.command}: {what} (--debug for the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
