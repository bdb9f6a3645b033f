"""The examples users start from (``examples/``): real scenes of the test split as ready request
bodies, with the answers and pictures of the committed default to compare against.

    python -m training.examples --logs data/logs --checkpoint checkpoints/default --out examples
    python -m training.examples --answers-only   # a new default's answers to the same bodies

Per example, from one test episode of its scenario: ``plan.json`` (the scene: its three camera
frames as PNG, its ego motion and command), ``imagine.json`` (the scene and the log's own next
4 s as the actions, so the imagined frames can be set beside ``future-*.png``, the frames the
camera really saw), ``surprise.json`` (the log's path as the factual, lateral offsets of it as
counterfactuals); each with ``*.answer.json`` and a picture from the checkpoint, in fp32 (bf16
answers differ in the last digits and sometimes in a token or two; the imagine answer is kept
without its frames, which ``imagine.jpg`` shows).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

from model_core import load_checkpoint
from service import oneshot
from service.frame_codec import encode_png

from .log_format import Episode, SceneRecord, episodes, scene_at
from .sim.driver import resized

ROUTES = ("plan", "imagine", "surprise")
LATERAL_OFFSETS = [-4.0, -2.0, 2.0, 4.0]  # m: a lane (4 m in highway-env) and half of one each way


def _ahead(rec: SceneRecord) -> float:
    """Distance to the nearest car ahead in the ego's lane now (inf where none)."""
    a = rec.agents[0]
    x = a[(np.abs(a[:, 1]) < 2.0) & (a[:, 0] > 3.0), 0]
    return float(x.min()) if len(x) else np.inf


def _turning(rec: SceneRecord) -> float:
    """Minus the heading change over the next 4 s, where the car moves steadily now (below 3
    m/s^2: the bicycle's heading jumps between steps make some states' accelerations spike)."""
    return -abs(rec.future[-1, 2]) if np.hypot(*rec.acceleration) < 3.0 else np.inf


# name -> (scenario, what the example shows, the rule that picks its scene among the episode's)
EXAMPLES = {
    "highway-dense": ("highway-dense", "dense highway traffic, the nearest car ahead in the ego's lane", _ahead),
    "merge": ("merge", "the main road by the merge ramp, midway", None),
    "roundabout": ("roundabout", "in the roundabout, where the next 4 s turn most", _turning),
    "racetrack": ("racetrack", "a racetrack curve, where the next 4 s turn most", _turning),
}


def pick(ep: Episode, cfg, key) -> SceneRecord:
    every = round(cfg.future_frame_interval_s / 0.5)
    recs = [
        r
        for f in range(len(ep.frame_steps))
        if (r := scene_at(ep, f, cfg.n_context_frames, every, cfg.n_future_frames, cfg.n_action_tokens)) is not None
    ]
    return recs[len(recs) // 2] if key is None else min(recs, key=key)


def scene_body(ep: Episode, rec: SceneRecord, cfg) -> dict:
    frames = resized(ep.frames[rec.context_frames], cfg)
    return {
        "frames": [encode_png(f) for f in frames],
        "ego": {
            "velocity": [round(float(v), 4) for v in rec.velocity],
            "acceleration": [round(float(v), 4) for v in rec.acceleration],
            "yaw_rate": round(float(rec.yaw_rate), 5),
        },
        "command": rec.command,
    }


def requests(ep: Episode, rec: SceneRecord, cfg) -> dict[str, dict]:
    scene = scene_body(ep, rec, cfg)
    path = [[round(float(v), 3) for v in p] for p in rec.future]  # 40 poses: the log's next 4 s
    return {
        "plan": {"scene": scene, "options": {"rounds": 3, "seed": 0}},
        "imagine": {"scene": scene, "actions": {"trajectory": path}, "options": {"seed": 0}},
        "surprise": {"scene": scene, "factual": {"trajectory": path}, "lateral_offsets": LATERAL_OFFSETS},
    }


def write_example(engine, out: Path, ep: Episode, rec: SceneRecord, what: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for route, raw in requests(ep, rec, engine.cfg).items():
        (out / f"{route}.json").write_text(json.dumps(raw))
    write_answers(engine, out)
    for k, f in enumerate(resized(ep.frames[rec.future_frames], engine.cfg)):
        t = (k + 1) * engine.cfg.future_frame_interval_s
        Image.fromarray(f).save(out / f"future-{t:g}s.png")
    (out / "source.json").write_text(
        json.dumps({"episode": rec.episode, "frame": rec.frame, "step": rec.step, "shows": what}, indent=1)
    )


def write_answers(engine, out: Path) -> None:
    """An example's answers and pictures from its request bodies (``<route>.json``)."""
    cfg = engine.describe()["config"]
    for route in ROUTES:
        _, body = oneshot.read_body(str(out / f"{route}.json"), route)
        answer = oneshot.local_answer(engine, route, body)
        pic = oneshot.picture(route, answer, body, cfg, engine)
        if route == "imagine":  # its frames are in the picture: noise-like textures, 60 KB each as PNG
            answer["frames_png"] = None
            pic.convert("RGB").resize((pic.width * 2 // 3, pic.height * 2 // 3)).save(out / "imagine.jpg", quality=80)
        else:
            pic.save(out / f"{route}.png")
        (out / f"{route}.answer.json").write_text(json.dumps(answer, indent=1))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", default="data/logs", help="log root whose test split to take the scenes from")
    ap.add_argument("--checkpoint", default="checkpoints/default")
    ap.add_argument("--out", default="examples")
    ap.add_argument(
        "--answers-only", action="store_true", help="the answers again from the examples' own bodies (no logs read)"
    )
    args = ap.parse_args(argv)
    engine = load_checkpoint(args.checkpoint, dtype="fp32")
    if args.answers_only:
        for name in EXAMPLES:
            write_answers(engine, Path(args.out) / name)
            print(f"{name}: answered again")
        return
    paths = episodes(args.logs, "test")
    for name, (scenario, what, key) in EXAMPLES.items():
        ep = Episode.load(next(p for p in paths if p.stem.startswith(scenario + "-")))
        rec = pick(ep, engine.cfg, key)
        write_example(engine, Path(args.out) / name, ep, rec, what)
        print(f"{name}: {rec.episode} frame {rec.frame} ({what})")


if __name__ == "__main__":
    main()
