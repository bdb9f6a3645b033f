"""Trajectories <-> acceleration tokens (paper 2.3 and appendix "Token Design").

Frames and units: the ego frame at the current time, x forward, y left, metres, seconds, radians;
accelerations in m/s^2 in the ego's *instantaneous* frame (a_x longitudinal along the direction
of travel, a_y lateral, to the left).

Encoding a trajectory (40 poses at 10 Hz, or NAVSIM's 8 poses at 0.5 s):
1. a cubic spline through the origin and the poses, with the current velocity as the initial
   slope, sampled every ``action_dt`` (the spline passes through the knots, so 10 Hz input is kept);
2. second-order finite differences, a_k = (p_{k+1} - 2 p_k + p_{k-1}) / dt^2 with
   p_{-1} = p_0 - v_0 dt, i.e. the exact inverse of the integrator below;
3. rotation into the heading of the velocity v_k (the heading is carried over where the car is
   nearly stopped or the velocity points backwards);
4. where an acceleration falls outside [-accel_max, accel_max] (a sudden change of the slip angle
   when a car's steering jumps, a lane change's turn-in, a tight curve), the accelerations within
   the grid whose integrated path comes nearest the given poses instead (``fit_accelerations``):
   the paper clips, which on its real-world logs loses little, but here clipping would integrate to
   a path metres away from the poses (4 m at 4 s on average over the 19% of highway-env training
   scenes that leave the grid); the grid and its range are the paper's;
5. a bilinear soft label over the four grid prototypes around (a_x, a_y). Grid centres are
   ``linspace(-accel_max, accel_max, action_grid)``, so every value inside the range has an exact
   representation.

Decoding: the expectation over the grid, or mode-aware decoding (a 1-3 component Gaussian
mixture fitted to the distribution, the best fit by total-variation error plus a per-component
penalty, one mode picked by top-p over the mixture weights, and the expectation inside it).
Integration: v_{k+1} = v_k + R(theta_k) a_k dt, p_{k+1} = p_k + v_{k+1} dt.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.interpolate import CubicSpline
from scipy.optimize import lsq_linear
from torch import Tensor

from .config import ModelConfig

STOPPED_SPEED = 0.05  # m/s: below this the heading is carried over
SMOOTHING = 1e-3  # fit_accelerations: m^2 of position error per (m/s^2)^2 of change between steps
FIT_ITERATIONS = 4
MODE_FIT_POINTS = 256  # grid points per distribution that mode-aware decoding fits


def quintic_blend(s: Tensor | np.ndarray):
    """Smooth 0 -> 1 ramp with zero velocity and acceleration at both ends, s in [0, 1]."""
    return s * s * s * (10 - 15 * s + 6 * s * s)


class ActionTokenizer:
    def __init__(self, cfg: ModelConfig) -> None:
        self.grid = cfg.action_grid
        self.accel_max = cfg.accel_max
        self.dt = cfg.action_dt
        self.n_steps = cfg.n_action_tokens
        self.vocab = cfg.action_vocab
        self.step = 2 * cfg.accel_max / (cfg.action_grid - 1)
        self.centres = torch.linspace(-cfg.accel_max, cfg.accel_max, cfg.action_grid, dtype=torch.float64)
        ax, ay = torch.meshgrid(self.centres, self.centres, indexing="ij")
        self.prototypes = torch.stack([ax.flatten(), ay.flatten()], dim=-1)  # (V, 2): id = ix * G + iy

    # ------------------------------------------------------------------ encoding
    def trajectory_to_accelerations(self, poses, velocity) -> np.ndarray:
        """poses: (N, 2|3) ego-frame positions (a heading column is ignored) at 10 Hz (N=40) or
        0.5 s (N=8); velocity: (vx, vy) now, m/s, ego frame. Returns (n_steps, 2) a_x, a_y: the exact
        inverse of the integrator where that stays within the grid, else the nearest path within it."""
        poses = np.asarray(poses, dtype=np.float64)
        v0 = np.asarray(velocity, dtype=np.float64).reshape(2)
        if poses.ndim != 2 or poses.shape[1] not in (2, 3):
            raise ValueError(f"trajectory must have shape (N, 2) or (N, 3), got {poses.shape}")
        if not np.isfinite(poses).all() or not np.isfinite(v0).all():
            raise ValueError("trajectory and velocity must be finite")
        n = poses.shape[0]
        horizon = self.n_steps * self.dt
        if n == self.n_steps:
            dt_in = self.dt
        elif n == 8:
            dt_in = horizon / 8
        else:
            raise ValueError(
                f"trajectory must have {self.n_steps} poses at {self.dt} s or 8 poses at {horizon / 8} s, got {n}"
            )
        t_in = np.concatenate([[0.0], dt_in * np.arange(1, n + 1)])
        xy = np.concatenate([np.zeros((1, 2)), poses[:, :2]])
        spline = CubicSpline(t_in, xy, axis=0, bc_type=((1, v0), "not-a-knot"))
        p = spline(self.dt * np.arange(self.n_steps + 1))  # (n_steps + 1, 2), p[0] = origin
        p_prev = np.concatenate([[p[0] - v0 * self.dt], p[:-1]])
        vel = (p - p_prev) / self.dt  # v_k for k = 0..n_steps, v_0 = velocity
        acc = (vel[1:] - vel[:-1]) / self.dt  # (n_steps, 2), current-ego frame
        heading = headings_from_velocity(torch.from_numpy(vel[None, :-1])).numpy()[0]
        out = _rotate(acc, -heading)
        if np.abs(out).max() <= self.accel_max:
            return out
        return self.fit_accelerations(p[1:], v0, heading)

    def fit_accelerations(self, target: np.ndarray, velocity: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """The accelerations (n_steps, 2), instantaneous frame, within [-accel_max, accel_max], whose
        integrated positions come nearest ``target`` (n_steps, 2) at 0.1 .. 4.0 s (least squares, a
        light penalty on the change of acceleration between steps). Positions are linear in the
        ego-frame accelerations, p_k = k dt v0 + dt^2 sum_{i<k} (k - i) R(theta_i) a_i, for given
        headings theta_i; the fit alternates solving for a with the headings fixed (from
        ``heading`` first) and taking the headings its velocities give."""
        n, dt, amax = self.n_steps, self.dt, self.accel_max
        k = np.arange(1, n + 1)
        lower = np.clip(k[:, None] - np.arange(n)[None, :], 0, None) * dt * dt  # (n, n): (k - i) dt^2, i < k
        rhs = (target - k[:, None] * dt * velocity[None, :]).reshape(-1)  # x and y of each step interleaved
        smooth = np.sqrt(SMOOTHING) * (np.eye(n, k=1) - np.eye(n))[:-1]  # (n - 1, n) differences
        M = np.zeros((2 * n + 2 * (n - 1), 2 * n))  # position rows (x, y of each step), then smoothing rows
        M[2 * n :: 2, 0::2], M[2 * n + 1 :: 2, 1::2] = smooth, smooth
        b = np.concatenate([rhs, np.zeros(2 * (n - 1))])
        for _ in range(FIT_ITERATIONS):
            c, s = np.cos(heading), np.sin(heading)
            # columns: a_x and a_y of each step (instantaneous frame), rotated into the ego frame
            M[0 : 2 * n : 2, 0::2], M[0 : 2 * n : 2, 1::2] = lower * c, -lower * s
            M[1 : 2 * n : 2, 0::2], M[1 : 2 * n : 2, 1::2] = lower * s, lower * c
            a = lsq_linear(M, b, bounds=(-amax, amax)).x.reshape(n, 2)
            vel = velocity[None, :] + np.cumsum(_rotate(a, heading), axis=0) * dt  # v_1 .. v_n
            vel = np.concatenate([velocity[None, :], vel[:-1]])  # v_0 .. v_{n-1}
            new = headings_from_velocity(torch.from_numpy(vel[None])).numpy()[0]
            converged, heading = np.abs(new - heading).max() < 1e-4, new
            if converged:
                break
        return np.clip(a, -amax, amax)

    def soft_labels(self, accel: Tensor) -> tuple[Tensor, Tensor]:
        """accel (..., 2) -> (ids (..., 4) long, weights (..., 4)): bilinear weights on the four
        neighbouring prototypes, after clipping to the grid."""
        a = accel.to(torch.float64).clamp(-self.accel_max, self.accel_max)
        u = (a + self.accel_max) / self.step  # continuous grid coordinate in [0, G-1]
        lo = u.floor().clamp(0, self.grid - 2)
        frac = u - lo
        lo = lo.long()
        ix = torch.stack([lo[..., 0], lo[..., 0], lo[..., 0] + 1, lo[..., 0] + 1], dim=-1)
        iy = torch.stack([lo[..., 1], lo[..., 1] + 1, lo[..., 1], lo[..., 1] + 1], dim=-1)
        fx, fy = frac[..., 0:1], frac[..., 1:2]
        w = torch.cat([(1 - fx) * (1 - fy), (1 - fx) * fy, fx * (1 - fy), fx * fy], dim=-1)
        return ix * self.grid + iy, w

    def dense_labels(self, accel: Tensor) -> Tensor:
        """(..., 2) -> (..., V) soft target distribution."""
        ids, w = self.soft_labels(accel)
        out = torch.zeros(*ids.shape[:-1], self.vocab, dtype=torch.float64)
        return out.scatter_add_(-1, ids, w)

    def hard_ids(self, accel: np.ndarray) -> np.ndarray:
        """accel (..., n_steps, 2) -> one prototype id per step (..., n_steps): the nearest grid
        point, with each step's rounding error carried into the next (error diffusion), so that
        the integrated velocity stays within half a grid step times dt of the exact one."""
        a = np.clip(np.asarray(accel, dtype=np.float64), -self.accel_max, self.accel_max)
        carry = np.zeros(a.shape[:-2] + (2,))
        out = np.empty(a.shape[:-1], dtype=np.int64)
        for h in range(a.shape[-2]):
            want = np.clip(a[..., h, :] + carry, -self.accel_max, self.accel_max)
            idx = np.rint((want + self.accel_max) / self.step).astype(np.int64).clip(0, self.grid - 1)
            carry = want - (idx * self.step - self.accel_max)
            out[..., h] = idx[..., 0] * self.grid + idx[..., 1]
        return out

    def tube(self, controls: Tensor, half_width: float) -> tuple[Tensor, Tensor]:
        """The grid's prototypes within ``half_width`` m/s^2 of ``controls`` (..., 2) in a_x and
        in a_y, after clipping them to the grid: (lo, hi) (..., 2) long, the first and last grid
        index on each axis. A tube narrower than the grid's step holds the nearest prototype."""
        a = controls.to(torch.float64).clamp(-self.accel_max, self.accel_max)
        u = (a + self.accel_max) / self.step
        near = u.round()
        lo = torch.minimum(torch.ceil(u - half_width / self.step - 1e-9), near).clamp(0, self.grid - 1)
        hi = torch.maximum(torch.floor(u + half_width / self.step + 1e-9), near).clamp(0, self.grid - 1)
        return lo.long(), hi.long()

    def tube_mask(self, lo: Tensor, hi: Tensor) -> Tensor:
        """(..., 2) grid bounds (``tube``) -> (..., V) bool: which prototypes lie inside."""
        g = torch.arange(self.grid, device=lo.device)
        ix = (g >= lo[..., :1]) & (g <= hi[..., :1])  # (..., G)
        iy = (g >= lo[..., 1:]) & (g <= hi[..., 1:])
        return (ix[..., :, None] & iy[..., None, :]).flatten(-2)

    def draw_in_tube(self, lo: Tensor, hi: Tensor, gen: torch.Generator) -> Tensor:
        """One prototype id per step drawn uniformly inside the tube (``tube``'s bounds (n, 2))."""
        u = torch.rand(lo.shape, generator=gen, dtype=torch.float64)
        idx = lo + (u * (hi - lo + 1).double()).long().clamp_max(hi - lo)
        return idx[..., 0] * self.grid + idx[..., 1]

    def encode(self, poses, velocity) -> tuple[Tensor, Tensor]:
        """Trajectory -> (ids (n_steps, 4), weights (n_steps, 4))."""
        return self.soft_labels(torch.from_numpy(self.trajectory_to_accelerations(poses, velocity)))

    # ------------------------------------------------------------------ decoding
    def expectation(self, probs: Tensor) -> Tensor:
        """(..., V) -> (..., 2) expected acceleration under the full distribution."""
        return probs.to(torch.float64) @ self.prototypes.to(probs.device)

    def mode_aware(
        self,
        probs: Tensor,
        top_p: float = 0.9,
        penalty: float = 0.05,
        generator: torch.Generator | None = None,
        iters: int = 12,
    ) -> Tensor:
        support = self.mode_support(probs, top_p, penalty, generator, iters)
        local = probs.to(torch.float64) * support
        local = local / local.sum(-1, keepdim=True).clamp_min(1e-300)
        return self.expectation(local)

    @torch.no_grad()
    def mode_support(
        self,
        probs: Tensor,
        top_p: float = 0.9,
        penalty: float = 0.05,
        generator: torch.Generator | None = None,
        iters: int = 12,
    ) -> Tensor:
        """(..., V) -> (..., V) bool: the support of one mode. Fit 1-3 component GMMs over the
        grid, keep the best by TV error + ``penalty`` per extra component, choose a mode by top-p
        on the mixture weights (the heaviest without a generator, sampled within the top-p set
        with one); the support is the grid points that mode is most responsible for.
        ``mode_aware`` returns the expectation of the distribution renormalised on it."""
        shape = probs.shape
        q = probs.reshape(-1, self.vocab).float()
        # the fit runs on each distribution's heaviest grid points, which hold all but a negligible
        # share of the mass of any distribution a model produces, at a fraction of the cost
        q, top = q.topk(min(MODE_FIT_POINTS, self.vocab), dim=-1)
        q = q / q.sum(-1, keepdim=True).clamp_min(1e-30)
        X = self.prototypes.to(q.device, torch.float32)[top]  # (M, P, 2)
        best_err = torch.full((q.shape[0],), math.inf, device=q.device)
        best_support = torch.ones_like(q, dtype=torch.bool)
        for k in (1, 2, 3):
            logp, pi = _fit_gmm(q, X, k, iters, self.step)
            resp = torch.softmax(logp, dim=1)  # (M, k, P)
            mix = torch.softmax(torch.logsumexp(logp, dim=1), dim=-1)  # the mixture on the points, normalised
            err = 0.5 * (q - mix).abs().sum(-1) + penalty * (k - 1)
            order = pi.argsort(dim=-1, descending=True)
            sorted_pi = pi.gather(-1, order)
            keep = (sorted_pi.cumsum(-1) - sorted_pi) < top_p
            if generator is None:
                pick = order[:, 0]
            else:
                w = (sorted_pi * keep).float().cpu()
                choice = torch.multinomial(w / w.sum(-1, keepdim=True), 1, generator=generator).to(q.device)
                pick = order.gather(-1, choice).squeeze(-1)
            support = resp.argmax(1) == pick[:, None]  # (M, P)
            support |= ~(q * support).sum(-1, keepdim=True).gt(0)  # an empty mode keeps everything
            better = err < best_err
            best_err = torch.where(better, err, best_err)
            best_support = torch.where(better[:, None], support, best_support)
        full = torch.zeros(q.shape[0], self.vocab, dtype=torch.bool, device=q.device)
        full.scatter_(1, top, best_support)
        return full.reshape(shape)

    def decode(
        self, probs: Tensor, velocity: Tensor, mode: str = "expectation", generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        """probs (B, n_steps, V), velocity (B, 2) -> accelerations (B, n_steps, 2) and poses (B, n_steps, 3)."""
        if mode == "expectation":
            acc = self.expectation(probs)
        elif mode == "mode_aware":
            acc = self.mode_aware(probs, generator=generator)
        else:
            raise ValueError(f"decoding must be 'expectation' or 'mode_aware', got {mode!r}")
        return {"accelerations": acc, "poses": self.integrate(acc, velocity)}

    def integrate(self, accel: Tensor, velocity: Tensor) -> Tensor:
        """accel (B, N, 2) in the instantaneous frame, velocity (B, 2) now -> poses (B, N, 3)
        (x, y, heading). Differentiable (the training losses use it) and in the dtype of
        ``accel`` (inference passes float64)."""
        v = velocity.to(accel.device, accel.dtype).reshape(-1, 2)
        p = torch.zeros_like(v)
        heading = _heading_step(v, torch.zeros_like(v[:, 0]))
        poses = []
        for k in range(accel.shape[1]):
            c, s = heading.cos(), heading.sin()
            ax, ay = accel[:, k, 0], accel[:, k, 1]
            v = v + torch.stack([c * ax - s * ay, s * ax + c * ay], -1) * self.dt
            p = p + v * self.dt
            # the heading of the new velocity: the pose's, and the next step's frame
            heading = _heading_step(v, heading)
            poses.append(torch.cat([p, heading[:, None]], dim=-1))
        return torch.stack(poses, dim=1)

    # ------------------------------------------------------------------ helpers
    def navsim_poses(self, poses: Tensor) -> Tensor:
        """(..., 40, 3) at 10 Hz -> (..., 8, 3) at 0.5 s."""
        stride = round(0.5 / self.dt)
        return poses[..., stride - 1 :: stride, :]

    def shift_laterally(self, poses: np.ndarray, offset_m: float) -> np.ndarray:
        """A counterfactual: the same trajectory moved ``offset_m`` to the left (negative: right),
        ramped in smoothly over the horizon."""
        poses = np.array(poses, dtype=np.float64)
        s = np.arange(1, poses.shape[0] + 1) / poses.shape[0]
        poses[:, 1] += offset_m * quintic_blend(s)
        return poses


def _rotate(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(N, 2) vectors rotated counter-clockwise by ``angle`` (N,)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], axis=-1)


def _heading_step(v: Tensor, carry: Tensor) -> Tensor:
    """Heading of velocity v (B, 2), keeping ``carry`` where nearly stopped or moving backwards."""
    # the speed test is on detached values: the heading's gradient flows through atan2 only
    vd = v.detach()
    moving = (vd.norm(dim=-1) > STOPPED_SPEED) & (vd[:, 0] * carry.detach().cos() + vd[:, 1] * carry.detach().sin() > 0)
    return torch.where(moving, torch.atan2(v[:, 1], v[:, 0]), carry)


def headings_from_velocity(vel: Tensor) -> Tensor:
    """(B, N, 2) velocities -> (B, N) headings with the carry rule of the integrator, starting at 0."""
    carry = torch.zeros(vel.shape[0], dtype=vel.dtype)
    out = []
    for k in range(vel.shape[1]):
        carry = _heading_step(vel[:, k], carry)
        out.append(carry)
    return torch.stack(out, dim=1)


def _fit_gmm(q: Tensor, X: Tensor, k: int, iters: int, step: float) -> tuple[Tensor, Tensor]:
    """Weighted EM of a k-component 2-D GMM to weights q (M, P) on points X (M, P, 2). Returns the
    joint log-densities log(pi_k N(X_p; mu_k, cov_k)) (M, k, P) and the mixture weights (M, k)."""
    M = q.shape[0]
    # initial means: the k highest peaks, suppressing neighbours within 5 grid steps
    qq = q.clone()
    means = []
    for _ in range(k):
        mu = X.gather(1, qq.argmax(-1)[:, None, None].expand(-1, 1, 2)).squeeze(1)  # (M, 2)
        means.append(mu)
        qq = qq.masked_fill(((X - mu[:, None]) ** 2).sum(-1) < (5 * step) ** 2, -1.0)
    mu = torch.stack(means, dim=1)  # (M, k, 2)
    var0 = (3 * step) ** 2
    cov = torch.zeros(M, k, 3, dtype=q.dtype, device=q.device)  # (sxx, sxy, syy)
    cov[..., 0], cov[..., 2] = var0, var0
    pi = torch.full((M, k), 1.0 / k, dtype=q.dtype, device=q.device)
    x, y = X[..., 0], X[..., 1]
    moments = torch.stack([torch.ones_like(x), x, y, x * x, x * y, y * y], dim=-1)  # (M, P, 6)
    for _ in range(iters):
        resp = torch.softmax(_log_joint(moments, mu, cov, pi), dim=1)  # (M, k, P)
        m = (resp * q[:, None, :]) @ moments  # weighted moments (M, k, 6)
        nk = m[..., 0].clamp_min(1e-12)
        pi = nk / nk.sum(-1, keepdim=True)
        mu = m[..., 1:3] / nk[..., None]
        cov = torch.stack(
            [
                m[..., 3] / nk - mu[..., 0] ** 2 + step**2,
                m[..., 4] / nk - mu[..., 0] * mu[..., 1],
                m[..., 5] / nk - mu[..., 1] ** 2 + step**2,
            ],
            dim=-1,
        )
    return _log_joint(moments, mu, cov, pi), pi


def _log_joint(moments: Tensor, mu: Tensor, cov: Tensor, pi: Tensor) -> Tensor:
    """log(pi_k N(X_p; mu_k, cov_k)) as one matmul of quadratic-form coefficients with the points'
    moments [1, x, y, x^2, xy, y^2] (M, P, 6): (M, k, P)."""
    a, b, d = cov[..., 0], cov[..., 1], cov[..., 2]
    det = (a * d - b * b).clamp_min(1e-12)
    mx, my = mu[..., 0], mu[..., 1]
    maha = torch.stack(
        [
            (d * mx * mx - 2 * b * mx * my + a * my * my) / det,
            (-2 * d * mx + 2 * b * my) / det,
            (-2 * a * my + 2 * b * mx) / det,
            d / det,
            -2 * b / det,
            a / det,
        ],
        dim=-1,
    )  # (M, k, 6)
    const = -0.5 * det.log() - math.log(2 * math.pi) + pi.clamp_min(1e-30).log()
    return -0.5 * (maha @ moments.transpose(1, 2)) + const[..., None]
