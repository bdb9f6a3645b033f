"""The decision head's scene term (``ModelConfig.decision_scene_head``): the other cars and the
road read off the context frames' tokens, and every decision's coarse trajectory judged against
them by the ranking's own rules (``geometry``): no contact within the margin, the time on the
road, the time to collision.

Why geometry and not another learned term: a sum of learned per-point scores agrees with the
oracle on at most 0.75 of the validation states whatever it reads, and on 0.88 even when given
each point's true contact and off-road; the default's logits with the scorer's own contact, road
and TTC checks on the cars' present positions and velocities (the road privileged) agree on 0.86
(``docs/experiments.md``). What has to be learned is what a frame shows, not what a decision
does: that is the perception here, trained on the simulator's positions and drivable area
(``training.scene``); what a decision does is computed.

The perception: a small convolutional net over the token grid (the three context frames of a
cell side by side, and the ego's speed; ``ModelConfig.scene_head_layers`` 3 x 3 convolutions)
gives per cell the logit of a car's centre lying in it,
that centre (an offset from the cell's), its velocity against the ego's, and a ``ROAD_SUBCELLS``
x ``ROAD_SUBCELLS`` map of the road inside the cell (0.5 m at 4 m tokens). Cars: the cells above
``CAR_THRESHOLD``, each moving at its velocity for the 4 s (constant velocity), as boxes of the
ego's size along their motion.

The judgement of every decision's 40 poses: ``no_contact`` (the ego box grown by
``COLLISION_MARGIN_M`` against every car at the same time), ``time_on_road`` (the share of the
4 s before the car's centre or a point ``ROAD_MARGIN_M`` to its side first leaves the road,
squared; beyond the frame the road is its edge's, extended), ``no_ttc`` (keeping its speed and
heading from any pose for the TTC horizons, the ego hits no car ahead of it); cars every
``CAR_CHECK_EVERY`` poses. The term added to the decision logits is ``SCENE_WEIGHT`` * log(G +
``SCENE_EPS``), G = no contact x time on road x (1 - ``TTC_SHARE`` (1 - no TTC)): nearly a mask,
whose survivors the head's own logits choose among (progress, comfort and what else is not
geometry). Boxes are tested only where their bounding circles meet, by projections on their four
axes, and TTC only for the decisions that contact and the road leave standing. The cost: about
1.5 ms a scene without a car in view, a little more with each car (``benchmarks/engine.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig
from .geometry import COLLISION_MARGIN_M, DT, EGO_LENGTH, EGO_WIDTH, PDMS_WEIGHTS, ROAD_MARGIN_M, TTC_HORIZONS_S

SCENE_HEAD_WIDTH = 128
ROAD_SUBCELLS = 8  # the road's map: each token's cell split into this many by this many (0.5 m at 4 m tokens)
SPEED_SCALE = 20.0  # m/s: the ego's speed as the net's input
VELOCITY_SCALE = 5.0  # m/s per unit of the net's velocity output
CAR_THRESHOLD = 0.5  # a cell holds a car above this probability
CAR_LOGIT = math.log(CAR_THRESHOLD / (1 - CAR_THRESHOLD))
MAX_CARS = 16  # the most probable cells kept per scene
CAR_MIN_SPEED = 1.0  # m/s: slower cars keep the ego frame's heading
# cars are checked at every this many poses (0.2 s: 2 m at 10 m/s closing, less than a box's
# length; the scorer checks every pose, ``tests/training/test_scene_head.py`` compares both)
CAR_CHECK_EVERY = 2
SCENE_WEIGHT = 10.0
SCENE_EPS = 1e-3
TTC_SHARE = PDMS_WEIGHTS["ttc"] / sum(PDMS_WEIGHTS.values())
OUTPUTS = 5 + ROAD_SUBCELLS**2  # car logit, centre offset (2), velocity (2), road logits


@dataclass
class SceneReading:
    """What the scene head reads off a batch of frames, per cell of the token grid (gh, gw)."""

    car_logit: Tensor  # (B, gh, gw) a car's centre lies in the cell
    car_xy: Tensor  # (B, gh, gw, 2) that centre, ego frame, m
    car_velocity: Tensor  # (B, gh, gw, 2) its velocity, ego frame, m/s
    road_logit: Tensor  # (B, gh * ROAD_SUBCELLS, gw * ROAD_SUBCELLS) the drivable area, row 0 the frame's top

    def rows(self, index) -> SceneReading:
        """The reading of the scenes ``index`` (of the batch dimension)."""
        return SceneReading(self.car_logit[index], self.car_xy[index], self.car_velocity[index], self.road_logit[index])


class SceneHead(nn.Module):
    def __init__(self, cfg: ModelConfig, width: int = SCENE_HEAD_WIDTH) -> None:
        super().__init__()
        self.cfg = cfg
        self.inp = nn.Conv2d(cfg.n_context_frames * cfg.d_model + 1, width, 1)
        convs = [(nn.Conv2d(width, width, 3, padding=1), nn.SiLU()) for _ in range(cfg.scene_head_layers)]
        self.body = nn.Sequential(nn.SiLU(), *(m for pair in convs for m in pair))
        self.out = nn.Conv2d(width, OUTPUTS, 1)

    def read(self, frame: Tensor, speed: Tensor) -> SceneReading:
        """frame: (B, gh, gw, F * d) the context frames' tokens (``path_head.frame_grid``); speed:
        (B,) the ego's, m/s."""
        w = self.inp.weight
        s = (speed.to(w.dtype) / SPEED_SCALE)[:, None, None, None].expand(*frame.shape[:3], 1)
        x = torch.cat([frame.to(w.dtype), s], -1).permute(0, 3, 1, 2)
        o = self.out(self.body(self.inp(x))).permute(0, 2, 3, 1).float()  # (B, gh, gw, OUTPUTS)
        B, gh, gw, _ = o.shape
        S = ROAD_SUBCELLS
        ego_velocity = torch.stack([speed.float(), torch.zeros_like(speed.float())], -1)[:, None, None]
        road = o[..., 5:].reshape(B, gh, gw, S, S).permute(0, 1, 3, 2, 4).reshape(B, gh * S, gw * S)
        centres = cell_centres(self.cfg, o.device)
        return SceneReading(o[..., 0], centres + o[..., 1:3], ego_velocity + VELOCITY_SCALE * o[..., 3:5], road)

    def forward(self, frame: Tensor, speed: Tensor, poses: Tensor) -> Tensor:
        """frame as ``read``; poses (B, N, 40, 3) every decision's coarse trajectory: (B, N) the
        term added to the decisions' logits."""
        return scene_term(self.cfg, self.read(frame, speed), poses)


def cell_centres(cfg: ModelConfig, device=None) -> Tensor:
    """(gh, gw, 2) the centre of each cell of the token grid, ego frame, m (row 0 the frame's top)."""
    gh, gw = cfg.grid_hw
    cell = cfg.patch_size / cfg.camera_px_per_m
    col0, row0 = cfg.camera_ego_px
    x = (torch.arange(gw, device=device) + 0.5) * cell - col0 / cfg.camera_px_per_m
    y = row0 / cfg.camera_px_per_m - (torch.arange(gh, device=device) + 0.5) * cell
    return torch.stack(torch.broadcast_tensors(x[None, :], y[:, None]), -1)


def scene_term(cfg: ModelConfig, reading: SceneReading, poses: Tensor) -> Tensor:
    """``SCENE_WEIGHT`` * log(G + ``SCENE_EPS``) (the module's docstring), (B, N) fp32."""
    poses = poses.float()
    cars = detected_cars(reading, poses.shape[2])
    g = time_on_road(cfg, poses, reading.road_logit)
    if cars.valid.any():  # TTC only where G is not 0 already
        g = g * no_contact(poses, cars)
        g = g * (1 - TTC_SHARE * (1 - no_ttc(poses, cars, among=g > 0)))
    return SCENE_WEIGHT * torch.log(g + SCENE_EPS)


@dataclass
class Cars:
    boxes: Tensor  # (B, T + 1, K, 5) x, y, heading, length, width at t = 0, 0.1 .. T * 0.1 s
    valid: Tensor  # (B, K)


def detected_cars(reading: SceneReading, steps: int) -> Cars:
    """The cells above ``CAR_THRESHOLD`` (at most ``MAX_CARS``, the most probable) as cars at
    constant velocity for ``steps`` steps of ``DT``."""
    B = reading.car_logit.shape[0]
    logit = reading.car_logit.reshape(B, -1)
    k = max(1, min(MAX_CARS, int((logit > CAR_LOGIT).sum(-1).max())))
    top, idx = logit.topk(k, dim=-1)
    xy = reading.car_xy.reshape(B, -1, 2).gather(1, idx[..., None].expand(-1, -1, 2))
    v = reading.car_velocity.reshape(B, -1, 2).gather(1, idx[..., None].expand(-1, -1, 2))
    t = DT * torch.arange(steps + 1, device=xy.device, dtype=xy.dtype)
    pos = xy[:, None] + t[None, :, None, None] * v[:, None]  # (B, T + 1, K, 2)
    moving = v.norm(dim=-1) > CAR_MIN_SPEED
    heading = torch.where(moving, torch.atan2(v[..., 1], v[..., 0]), torch.zeros_like(v[..., 0]))
    size = torch.tensor([EGO_LENGTH, EGO_WIDTH], device=xy.device, dtype=xy.dtype)
    boxes = torch.cat(
        [pos, heading[:, None, :, None].expand(-1, steps + 1, -1, 1), size.expand(B, steps + 1, k, 2)], -1
    )
    return Cars(boxes, top > CAR_LOGIT)


def boxes_touch(
    dx: Tensor, dy: Tensor, heading: Tensor, box: Tensor, half: tuple[float, float]
) -> tuple[Tensor, Tensor]:
    """The separating-axis test of the ego's rectangle (half length and width ``half``, at the origin
    with ``heading``) against a car's (``box`` (..., 5), its centre ``dx``, ``dy`` from the ego's) by
    projections on the four axes of the two: (touch, the car's centre ahead along the ego's axis)."""
    hl, hw = half
    c, s = torch.cos(heading), torch.sin(heading)
    cc, sc = torch.cos(box[..., 2]), torch.sin(box[..., 2])
    lc, wc = 0.5 * box[..., 3], 0.5 * box[..., 4]
    along = dx * c + dy * s
    cos_d, sin_d = (c * cc + s * sc).abs(), (s * cc - c * sc).abs()
    touch = along.abs() <= hl + lc * cos_d + wc * sin_d
    touch &= (dy * c - dx * s).abs() <= hw + lc * sin_d + wc * cos_d
    touch &= (dx * cc + dy * sc).abs() <= lc + hl * cos_d + hw * sin_d
    touch &= (dy * cc - dx * sc).abs() <= wc + hl * sin_d + hw * cos_d
    return touch, along


def _hits(
    poses: Tensor,
    cars: Cars,
    t_car: Tensor,
    margin: tuple[float, float],
    ahead: bool = False,
    among: Tensor | None = None,
) -> Tensor:
    """(B, N) whether the ego box at any of the poses (B, N, T, 3), grown by ``margin``, touches a
    car at steps ``t_car`` (T,); with ``ahead``, only a car whose centre is ahead of the ego at that
    pose; with ``among`` (B, N), only those decisions are tested (the others: False). Only the
    pairs whose bounding circles meet are tested box against box (``boxes_touch``)."""
    half = (0.5 * EGO_LENGTH + margin[0], 0.5 * EGO_WIDTH + margin[1])
    box = cars.boxes[:, t_car]  # (B, T, K, 5)
    dx = box[:, None, ..., 0] - poses[..., 0, None]  # (B, N, T, K)
    dy = box[:, None, ..., 1] - poses[..., 1, None]
    reach = 0.5 * torch.hypot(box[..., 3], box[..., 4]) + math.hypot(*half)  # (B, T, K)
    near = (dx.square() + dy.square() <= reach[:, None].square()) & cars.valid[:, None, None, :]
    if among is not None:
        near &= among[:, :, None, None]
    hit = torch.zeros(poses.shape[:2], dtype=torch.bool, device=poses.device)
    b, n, t, k = near.nonzero(as_tuple=True)
    if len(b):
        touch, along = boxes_touch(dx[b, n, t, k], dy[b, n, t, k], poses[b, n, t, 2], box[b, t, k], half)
        if ahead:
            touch &= along > 0
        hit[b[touch], n[touch]] = True
    return hit


def no_contact(poses: Tensor, cars: Cars, every: int = CAR_CHECK_EVERY) -> Tensor:
    """(B, N) 1 where no pose's box (every ``every``-th pose), grown by ``COLLISION_MARGIN_M``,
    touches a car at the same time."""
    steps = torch.arange(every, poses.shape[2] + 1, every, device=poses.device)
    return (~_hits(poses[:, :, steps - 1], cars, steps, COLLISION_MARGIN_M)).float()


def no_ttc(poses: Tensor, cars: Cars, every: int = CAR_CHECK_EVERY, among: Tensor | None = None) -> Tensor:
    """(B, N) 1 where, keeping its speed and heading from any pose (every ``every``-th) for each
    of ``TTC_HORIZONS_S``, the ego would not hit a car ahead of it (the car at that later time,
    4 s at most); with ``among`` (B, N), only those decisions are checked (the others: 1)."""
    T = poses.shape[2]
    xy = torch.cat([torch.zeros_like(poses[:, :, :1, :2]), poses[..., :2]], 2)
    steps = torch.arange(every, T + 1, every, device=poses.device)
    velocity = ((xy[:, :, 1:] - xy[:, :, :-1]) / DT)[:, :, steps - 1]
    at = poses[:, :, steps - 1]
    moved = torch.cat([torch.cat([at[..., :2] + velocity * h, at[..., 2:]], -1) for h in TTC_HORIZONS_S], 2)
    t_car = torch.cat([torch.clamp(steps + round(h / DT), max=T) for h in TTC_HORIZONS_S])
    return (~_hits(moved, cars, t_car, (0.0, 0.0), ahead=True, among=among)).float()


def road_logits(cfg: ModelConfig, poses: Tensor, road_logit: Tensor) -> Tensor:
    """(B, N, T, 3) the road map (``SceneReading.road_logit``) read at every pose's centre and at
    a point ``ROAD_MARGIN_M`` to either side of it; a point outside the frame reads the map at the
    frame's nearest edge (the road extended)."""
    h = poses[..., 2]
    side = ROAD_MARGIN_M * torch.stack([-torch.sin(h), torch.cos(h)], -1)
    pts = torch.stack([poses[..., :2], poses[..., :2] + side, poses[..., :2] - side], -2)  # (B, N, T, 3, 2)
    col = cfg.camera_ego_px[0] + cfg.camera_px_per_m * pts[..., 0]
    row = cfg.camera_ego_px[1] - cfg.camera_px_per_m * pts[..., 1]
    g = torch.stack([2 * col / cfg.image_width - 1, 2 * row / cfg.image_height - 1], -1)
    B, N, T = poses.shape[:3]
    z = F.grid_sample(
        road_logit[:, None].float(), g.reshape(B, 1, -1, 2), mode="bilinear", padding_mode="border", align_corners=False
    )
    return z.reshape(B, N, T, 3)


def time_on_road(cfg: ModelConfig, poses: Tensor, road_logit: Tensor) -> Tensor:
    """(B, N) the share of the 4 s before the car's centre or a point ``ROAD_MARGIN_M`` to either
    side of it first leaves the road map (``road_logits``), squared."""
    return _time_on_road(road_logits(cfg, poses, road_logit))


def _time_on_road(z: Tensor) -> Tensor:
    T = z.shape[2]
    on = (z > 0).all(-1)
    first_off = torch.where(on.all(-1), T, torch.argmin(on.to(torch.uint8), dim=-1))
    return (first_off.float() / T) ** 2


@dataclass
class Judgement:
    """What the scene term finds of each trajectory, each check made in full (B, N), fp32."""

    no_contact: Tensor  # 1: no pose's box touches a car (``no_contact``)
    time_on_road: Tensor  # the share of the 4 s on the road, squared (``time_on_road``)
    no_ttc: Tensor  # 1: keeping speed and heading it hits no car ahead (``no_ttc``)
    road_margin: Tensor  # the least road logit along it (``road_logits``): below 0 it leaves the road

    def columns(self, index) -> Judgement:
        """The judgement of the trajectories ``index`` (of the second dimension)."""
        return Judgement(*(getattr(self, f.name)[:, index] for f in fields(self)))


def judge(cfg: ModelConfig, reading: SceneReading, poses: Tensor) -> Judgement:
    """Every trajectory (poses (B, N, 40, 3)) judged against a reading in full: the scene term's
    checks (``scene_term`` skips TTC where G is 0 already) and the road's margin."""
    poses = poses.float()
    cars = detected_cars(reading, poses.shape[2])
    z = road_logits(cfg, poses, reading.road_logit)
    ones = torch.ones(poses.shape[:2], device=poses.device)
    contact, ttc = (no_contact(poses, cars), no_ttc(poses, cars)) if cars.valid.any() else (ones, ones)
    return Judgement(contact, _time_on_road(z), ttc, z.flatten(2).amin(-1))
