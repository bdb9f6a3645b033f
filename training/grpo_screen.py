"""Candidates chosen by driving (``training.grpo --screen-every``): the 4 s judges of GRPO's reward
(scorer and simulator) rank every post-trained policy ahead of its start where the closed loop
does not, and one run's outcome varies with its seed more than between variants. So every
``screen_every`` steps (and at step 0, the start itself) the policy is exported as served (bf16,
adapter merged) and drives ``screen_seeds`` training seeds per scenario closed loop
(``closed_loop``, from ``SCREEN_FIRST_SEED`` on: seeds no state and no refresh drives); the run
keeps the weights that failed (collided or left the road) least there, ties to the faster, and
exports those. The validation and test splits are never driven here."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

from torch import Tensor

from .closed_loop import closed_loop

SCREEN_FIRST_SEED = 3000  # the states drive training seeds from 1000 (``recipes/grpo.toml``), the refreshes from 5000


def drive_training_seeds(checkpoint: Path, per_scenario: int, workers: int = 2) -> dict:
    """The checkpoint's closed loop (``closed_loop``'s summary) on ``per_scenario`` training seeds
    per scenario from ``SCREEN_FIRST_SEED`` on, in ``workers`` processes."""
    return closed_loop(None, per_scenario, "train", ("model",), str(checkpoint), workers, SCREEN_FIRST_SEED)["model"]


class Screen:
    """The best screened weights so far (the trainable tensors) and each screening's figures."""

    def __init__(
        self,
        run: Path,
        per_scenario: int,
        best: dict | None = None,
        judge: Callable[[Path, int], dict] = drive_training_seeds,
    ) -> None:
        """``best``: a resumed run's (``Screen.best``, as saved with the run's state)."""
        self.dir = run / "screen"
        self.per_scenario, self.judge = per_scenario, judge
        self.best = best  # {"step", "failure", "speed", "weights"}

    def __call__(self, step: int, weights: dict[str, Tensor], export: Callable[[Path], Path]) -> dict[str, float]:
        """Drive the policy as ``export(dir)`` writes it; keep ``weights`` if it is the best yet.
        Returns the screening's figures, failure per scenario too."""
        drove = self.judge(export(self.dir), self.per_scenario)
        shutil.rmtree(self.dir, ignore_errors=True)
        failure, speed = drove["failure_rate"], drove["mean_speed"]
        if self.best is None or (failure, -speed) < (self.best["failure"], -self.best["speed"]):
            self.best = {"step": step, "failure": failure, "speed": speed, "weights": weights}
        return {
            "screen_failure": failure,
            "screen_collision": drove["collision_rate"],
            "screen_offroad": drove["offroad_rate"],
            "screen_speed": speed,
            "screen_best_step": self.best["step"],
            **{f"screen_failure_{sc}": v["failure_rate"] for sc, v in drove["by_scenario"].items()},
        }
