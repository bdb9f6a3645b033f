"""The risk of a counterfactual (``WorldActionModel.surprise``): the probability that its
trajectory is unsafe within the 4 s (a collision, or off the drivable area: the scorer's NC or
DAC 0 against the true future), for a calling service to threshold.

Surprise alone cannot be that number: across scenes its scale differs by scenario and it ranks
unsafe against safe counterfactuals below their plain distance from the factual path
(``docs/experiments.md``). The scene term's own check of a trajectory (``scene_head.judge``:
contact with the cars it reads off the frames, the time on the road and its least margin, TTC)
is what says unsafe; the surprise and the distance from the factual trajectory are two more
features. The risk is a logistic of ``RISK_FEATURES`` whose weights
(``ModelConfig.risk_weights``: one per feature, then the bias) are fitted on the validation
split's counterfactuals (``training.risk``), so that it is calibrated there; without them, or
without a scene head, no risk is reported.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .config import RISK_FEATURES
from .scene_head import Judgement

SURPRISE_FLOOR = 1e-3  # nats: log(S + this) is the surprise's feature (S(A, A) = 0)
MARGIN_CLIP = 10.0  # the road margin's logit is clipped to +- this
DISTANCE_SCALE = 5.0  # m: the distance from the factual trajectory as a feature, in these units


def risk_features(j: Judgement, surprise: Tensor, distance: Tensor) -> Tensor:
    """(N, len(RISK_FEATURES)) of one scene's judgement (1, N), surprise (N,) and distance of each
    trajectory from the factual one (N,, m: ``SurpriseResult.distance_m``), fp32."""
    cols = {
        "contact": 1.0 - j.no_contact[0],
        "off_road": 1.0 - j.time_on_road[0].sqrt(),  # the share of the 4 s after it first leaves the road
        "ttc": 1.0 - j.no_ttc[0],
        "road_margin": j.road_margin[0].clamp(-MARGIN_CLIP, MARGIN_CLIP) / MARGIN_CLIP,
        "log_surprise": torch.log(surprise.float() + SURPRISE_FLOOR),
        "distance": distance.float() / DISTANCE_SCALE,
    }
    return torch.stack([cols[name].float().cpu() for name in RISK_FEATURES], -1)


def risk(weights: tuple[float, ...], features: Tensor) -> Tensor:
    """P(unsafe) (N,) of ``risk_features`` under ``weights`` (``ModelConfig.risk_weights``)."""
    w = torch.tensor(weights, dtype=torch.float64)
    return torch.sigmoid(features.double() @ w[:-1] + w[-1])
