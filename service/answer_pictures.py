"""Pictures of the answers, drawn from the answers' JSON (so the same for a local call and one
over HTTP): the plan on the current camera frame, the imagine strip (context, then imagined frames,
labelled by time), the surprise chart (per counterfactual and future frame).

The camera geometry is the model's (``/v1/model``'s config): a bird's-eye view rotated so that the
ego drives to the right of the image, ``camera_px_per_m`` pixels per metre, the ego's centre at
``camera_ego_px`` (column, row); ego-frame y (left) is up in the image.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

SCALE = 2  # pictures are drawn at twice the model's resolution
COLOURS = [(255, 64, 64), (64, 160, 255), (255, 200, 0), (0, 220, 120), (200, 90, 255), (255, 140, 0)]
EGO_LENGTH_M, EGO_WIDTH_M = 5.0, 2.0  # the box marking the ego (highway-env's car)
LABEL_H = 14  # px of the label band above each frame of a strip


def camera_px(cfg: dict, xy: np.ndarray) -> np.ndarray:
    """Ego-frame (x forward, y left) metres (N, 2) -> image (column, row) pixels at ``SCALE``."""
    col0, row0 = cfg["camera_ego_px"]
    ppm = cfg["camera_px_per_m"]
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.stack([col0 + xy[:, 0] * ppm, row0 - xy[:, 1] * ppm], axis=1) * SCALE


def _upscaled(frame: np.ndarray | None, cfg: dict) -> Image.Image:
    """The frame at ``SCALE`` x the model's size (grey where there is none)."""
    size = (cfg["image_width"] * SCALE, cfg["image_height"] * SCALE)
    if frame is None:
        return Image.new("RGB", size, (110, 110, 110))
    return Image.fromarray(np.asarray(frame, dtype=np.uint8)).resize(size, Image.NEAREST)


def plan_picture(frame: np.ndarray | None, answer: dict, cfg: dict) -> Image.Image:
    """Each sample of a plan answer's first result drawn on the current frame: the path up to
    where it leaves the image, a dot every second, the ego's box, and the first sample's decision."""
    img = _upscaled(frame, cfg)
    draw = ImageDraw.Draw(img)
    w, h = img.size
    ego = camera_px(cfg, [[0.0, 0.0]])[0]
    half = np.array([EGO_LENGTH_M, EGO_WIDTH_M]) * cfg["camera_px_per_m"] * SCALE / 2
    draw.rectangle([*(ego - half), *(ego + half)], outline=(255, 255, 255), width=2)
    samples = answer["results"][0]["samples"]
    for k, s in enumerate(samples):
        colour = COLOURS[k % len(COLOURS)]
        pts = camera_px(cfg, np.concatenate([[[0.0, 0.0]], np.asarray(s["poses"])[:, :2]]))
        inside = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
        last = len(pts) if inside.all() else int(np.argmin(inside))  # up to the first point outside
        if last >= 2:
            draw.line([tuple(p) for p in pts[:last]], fill=colour, width=3)
        for p in pts[10:last:10]:  # every second (10 Hz poses)
            draw.ellipse([p[0] - 3, p[1] - 3, p[0] + 3, p[1] + 3], fill=colour)
    d = samples[0]["decision"]
    draw.text((4, 2), f"{d['lateral']} / {d['longitudinal']}  p={d['probability']:.2f}", fill=(255, 255, 255))
    return img


def _labelled(frames: list[Image.Image], labels: list[str], gap_after: int | None = None) -> Image.Image:
    """Frames side by side with a label above each, and a gap after frame ``gap_after``."""
    w, h = frames[0].size
    gap = 8
    width = w * len(frames) + (gap if gap_after is not None else 0)
    out = Image.new("RGB", (width, h + LABEL_H), (20, 20, 20))
    draw = ImageDraw.Draw(out)
    x = 0
    for k, (f, label) in enumerate(zip(frames, labels, strict=True)):
        out.paste(f, (x, LABEL_H))
        draw.text((x + 4, 1), label, fill=(230, 230, 230))
        x += w + (gap if k == gap_after else 0)
    return out


def imagine_strip(context: list[np.ndarray | None], answer_frames: list[np.ndarray], times_s: list[float], cfg: dict):
    """The context frames (oldest first, labelled t - ... s and "now"), then the imagined frames
    labelled by their time ahead."""
    n = len(context)
    dt = cfg["context_frame_interval_s"]
    labels = [f"now - {(n - 1 - k) * dt:g} s" if k < n - 1 else "now" for k in range(n)]
    labels += [f"imagined +{t:g} s" for t in times_s]
    frames = [_upscaled(f, cfg) for f in context] + [_upscaled(f, cfg) for f in answer_frames]
    return _labelled(frames, labels, gap_after=n - 1)


def surprise_chart(answer: dict) -> Image.Image:
    """A row per counterfactual, riskiest first (named with its risk where the answer gives one):
    its overall surprise as a bar, and a cell per future frame shaded by that frame's surprise (nats)."""
    items, times = answer["items"], answer["frame_times_s"]
    top = max([it["surprise"] for it in items] + [max(it["per_frame"]) for it in items] + [1e-9])
    row_h, name_w, bar_w, cell_w = 20, 150, 160, 56
    width = name_w + bar_w + cell_w * len(times) + 10
    out = Image.new("RGB", (width, row_h * (len(items) + 1) + 6), (255, 255, 255))
    draw = ImageDraw.Draw(out)
    draw.text((4, 4), "counterfactual", fill=(0, 0, 0))
    draw.text((name_w, 4), "surprise (nats)", fill=(0, 0, 0))
    for j, t in enumerate(times):
        draw.text((name_w + bar_w + j * cell_w + 4, 4), f"+{t:g} s", fill=(0, 0, 0))
    for i, it in enumerate(items):
        y = row_h * (i + 1) + 2
        name = f"offset {it['lateral_offset_m']:+g} m" if it["kind"] == "lateral_offset" else f"#{it['index']}"
        if it.get("risk") is not None:
            name += f", risk {it['risk']:.2f}"
        draw.text((4, y + 4), name, fill=(0, 0, 0))
        length = int((bar_w - 50) * it["surprise"] / top)
        draw.rectangle([name_w, y + 3, name_w + max(length, 1), y + row_h - 3], fill=(220, 80, 60))
        draw.text((name_w + length + 4, y + 4), f"{it['surprise']:.3f}", fill=(0, 0, 0))
        for j, v in enumerate(it["per_frame"]):
            shade = int(255 * (1 - min(v / top, 1.0)))
            x = name_w + bar_w + j * cell_w
            draw.rectangle([x, y + 1, x + cell_w - 2, y + row_h - 1], fill=(255, shade, shade))
            draw.text((x + 4, y + 4), f"{v:.3f}", fill=(0, 0, 0))
    return out
