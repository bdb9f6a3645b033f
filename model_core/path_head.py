"""The decision head's path term (``ModelConfig.decision_path_head``): each decision scored by
what lies on its own coarse path in the current camera frame.

A decision's outcome is a matter of geometry: whether its path runs into a car or off the road,
in the next 4 s. An oracle that knows only the cars' current positions and velocities and the
road, and scores every decision with the project's scorer, agrees with the privileged oracle on
0.96 of the validation states (``docs/experiments.md``); a linear head on the decision query's
state agrees on 0.65 whatever the data. This head puts the geometry in: the embeddings of the
context frames' visual tokens (a bird's-eye grid in metres around the ego; the three frames of a
cell side by side, so that motion shows) are read at the points each decision's path reaches
every 0.5 s (bilinear, ``F.grid_sample``), each point with the embedding of its time (and of
being out of sight); a small MLP scores each point and their sum is added to the decision head's
logit. The token embeddings, not the backbone's last states: at the context's positions those
are trained by nothing (only the keys and values before them are read). What it learns is local (a car here at 2 s, the
road's edge there) and shared by every decision and every place, so it learns from few episodes.
The last layer starts at zero: an added head serves the decisions of the model it was added to.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig

PATH_HEAD_WIDTH = 64
PATH_POINT_STEPS = tuple(range(4, 40, 5))  # the coarse trajectory's poses read: 0.5, 1.0, ... 4.0 s


class PathHead(nn.Module):
    def __init__(self, cfg: ModelConfig, width: int = PATH_HEAD_WIDTH) -> None:
        super().__init__()
        self.cfg = cfg
        self.proj = nn.Linear(cfg.n_context_frames * cfg.d_model, width)
        self.time = nn.Parameter(torch.zeros(len(PATH_POINT_STEPS), width))
        self.unseen = nn.Parameter(torch.zeros(width))  # a point outside the frame
        self.mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, 1))

    def reset_output(self) -> PathHead:
        """Zero the last layer: the term starts at 0 for every decision."""
        with torch.no_grad():
            self.mlp[-1].weight.zero_()
            self.mlp[-1].bias.zero_()
        return self

    def grid(self, points: Tensor) -> Tensor:
        """Ego-frame points (..., 2) metres (x forward, y left) -> the frame's normalised
        coordinates (..., 2) (column, row) in [-1, 1] where in sight (``F.grid_sample``'s)."""
        cfg = self.cfg
        col = cfg.camera_ego_px[0] + cfg.camera_px_per_m * points[..., 0]
        row = cfg.camera_ego_px[1] - cfg.camera_px_per_m * points[..., 1]
        return torch.stack([2 * col / cfg.image_width - 1, 2 * row / cfg.image_height - 1], -1)

    def forward(self, frame: Tensor, points: Tensor) -> Tensor:
        """frame: (B, gh, gw, F * d) the context frames' tokens (``frame_grid``); points: (B, N, P, 2) each
        decision's path at ``PATH_POINT_STEPS``: (B, N) the term added to the decisions' logits."""
        f = self.proj(frame.to(self.proj.weight.dtype)).permute(0, 3, 1, 2)  # (B, width, gh, gw)
        g = self.grid(points.to(f.dtype))
        z = F.grid_sample(f, g, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B, width, N, P)
        z = z.permute(0, 2, 3, 1)
        unseen = (g.abs() > 1).any(-1, keepdim=True).to(z.dtype)
        z = z + self.time + unseen * self.unseen
        return self.mlp(z).squeeze(-1).sum(-1).float()


def decision_poses(decisions, speeds: list[float]) -> Tensor:
    """(B, N, 40, 3) every decision's coarse trajectory (``DecisionVocabulary.trajectories``) at
    each row's speed, fp32."""
    return torch.from_numpy(np.stack([decisions.trajectories(v) for v in speeds]).astype(np.float32))


def path_points(poses: Tensor) -> Tensor:
    """(B, N, P, 2) every decision's coarse path at ``PATH_POINT_STEPS``, of its trajectory
    ``poses`` (B, N, 40, 3) (``decision_poses``)."""
    return poses[:, :, PATH_POINT_STEPS, :2].contiguous()


def frame_grid(cfg: ModelConfig, x: Tensor, start: int) -> Tensor:
    """The context frames' token embeddings on their grid, the frames of a cell side by side
    (oldest first): (B, gh, gw, n_context_frames * d), of embeddings ``x`` whose frames segment
    starts at ``start``."""
    gh, gw = cfg.grid_hw
    F_, n = cfg.n_context_frames, cfg.tokens_per_frame
    grid = x[:, start : start + F_ * n].reshape(x.shape[0], F_, gh, gw, x.shape[-1])
    return grid.permute(0, 2, 3, 1, 4).reshape(x.shape[0], gh, gw, F_ * x.shape[-1])
