"""Flock metrics from rollouts (paper: "Results").

All metrics read a :class:`Trajectory`: positions and velocities ``[T, N, 2]`` of one
fleet at times ``t_k = k dt`` (``k = 0`` is the initial state) and the commanded heading
and speed per step. The settled window is the last ``settle_window`` seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from compass_rl import keys
from compass_rl.config import COMM_RADIUS


@dataclass(frozen=True)
class Trajectory:
    """One fleet's flight.

    Attributes:
        pos, vel: ``[T, N, 2]`` arrays (m, m/s).
        target_heading, target_speed: ``[T]`` commanded heading (deg) and speed (m/s).
        dt: seconds between consecutive states.
    """

    pos: np.ndarray
    vel: np.ndarray
    target_heading: np.ndarray
    target_speed: np.ndarray
    dt: float

    @property
    def times(self) -> np.ndarray:
        """Time of every state in seconds ``[T]``."""
        return np.arange(self.pos.shape[0]) * self.dt

    @classmethod
    def from_rollout(cls, rollout, *, dt: float, fleet: int = 0) -> "Trajectory":
        """From an ``env.rollout(...)`` tensordict ``[B, T]``: the initial state and every
        ``next`` state of fleet ``fleet`` (so ``T + 1`` states)."""
        td = rollout[fleet]

        def series(key):
            first = td[key][:1]
            return np.concatenate([first.cpu().numpy(), td["next", *key][:].cpu().numpy()])

        heading = series(keys.TARGET_HEADING)[:, 0, 0]
        speed = series(keys.TARGET_SPEED)[:, 0, 0]
        return cls(pos=series(keys.POSITION), vel=series(keys.VELOCITY),
                   target_heading=heading, target_speed=speed, dt=dt)


def heading_error_deg(heading, target):
    """The paper's ``e_h = |(theta - theta_hat + 180) mod 360 - 180|`` (degrees)."""
    return np.abs(np.mod(np.asarray(heading) - np.asarray(target) + 180.0, 360.0) - 180.0)


def com_heading_deg(vel: np.ndarray) -> np.ndarray:
    """Aeronautical heading of the centre-of-mass velocity ``[..., N, 2] -> [...]``."""
    v = vel.mean(axis=-2)
    return np.mod(np.degrees(np.arctan2(v[..., 0], v[..., 1])), 360.0)


def fragment_labels(pos: np.ndarray, r_c: float) -> np.ndarray:
    """The connected component of every robot in the ``r_c`` graph of positions ``[N, 2]``
    (labels ``0 .. fragments - 1``)."""
    n = pos.shape[0]
    pairs = cKDTree(pos).query_pairs(r_c, output_type="ndarray") if r_c > 0 else np.empty((0, 2))
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def fragments(pos: np.ndarray, r_c: float) -> int:
    """Connected components of the ``r_c`` graph of positions ``[N, 2]``."""
    return int(fragment_labels(pos, r_c).max()) + 1


def largest_fragment_share(pos: np.ndarray, r_c: float) -> float:
    """Share of the robots in the largest connected component (1.0: one flock).

    Tells a flock that lost one straggler (63/64) from one split in half (0.5), which the
    fragment count alone does not."""
    return _largest_share(fragment_labels(pos, r_c))


def _largest_share(labels: np.ndarray) -> float:
    return float(np.bincount(labels).max() / labels.shape[0])


def nn_distances(pos: np.ndarray) -> np.ndarray:
    """Distance from each robot to its nearest neighbour ``[N]``."""
    return cKDTree(pos).query(pos, k=2)[0][:, 1]


def nn_cv(pos: np.ndarray) -> float:
    """Coefficient of variation (std / mean) of nearest-neighbour distances; 0 on a lattice."""
    if pos.shape[0] < 2:
        return float("nan")
    d = nn_distances(pos)
    return float(d.std() / d.mean())


def velocity_variance(vel: np.ndarray) -> np.ndarray:
    """Mean squared deviation of velocities about the fleet mean, ``[..., N, 2] -> [...]``."""
    return ((vel - vel.mean(axis=-2, keepdims=True)) ** 2).sum(-1).mean(-1)


def nn_cv_series(traj: Trajectory) -> np.ndarray:
    """NN-distance CV at every state ``[T]``."""
    return np.array([nn_cv(p) for p in traj.pos])


def flock_metrics(traj: Trajectory, *, r_c: float = COMM_RADIUS, settle_window: float = 15.0) -> dict:
    """Scalar metrics of one flight over its settled window (the last ``settle_window`` s).

    Returns:
        ``heading_error_deg``: error of the heading of the mean COM velocity over the
        window (``None`` when the window commands a stop); ``heading_error_final_deg``:
        at the last state; ``fragments`` (last state) and ``fragments_max`` (over the
        window); ``velocity_variance`` (mean over the window); ``nn_cv`` (mean over the
        window); ``mean_speed`` of the robots and ``com_speed`` (means over the window);
        ``final_mean_speed``; and the window's ``target_speed`` and ``target_heading``.
    """
    T = traj.pos.shape[0]
    start = max(0, T - 1 - int(round(settle_window / traj.dt)))
    window = slice(start, T)
    vel = traj.vel[window]
    moving = bool(np.all(traj.target_speed[window] > 0))
    target = float(traj.target_heading[-1])
    com_vel = vel.mean(axis=(0, 1))
    heading = float(np.mod(np.degrees(np.arctan2(com_vel[0], com_vel[1])), 360.0))
    labels = [fragment_labels(p, r_c) for p in traj.pos[window]]
    frags = [int(lab.max()) + 1 for lab in labels]
    return {
        "heading_error_deg": float(heading_error_deg(heading, target)) if moving else None,
        "com_heading_deg": heading if moving else None,
        "heading_error_final_deg": (float(heading_error_deg(com_heading_deg(traj.vel[-1]), target))
                                    if moving else None),
        "fragments": frags[-1],
        "fragments_max": int(max(frags)),
        "largest_fragment_share": _largest_share(labels[-1]),
        "velocity_variance": float(velocity_variance(vel).mean()),
        "nn_cv": float(np.mean([nn_cv(p) for p in traj.pos[window]])),
        "mean_speed": float(np.linalg.norm(vel, axis=-1).mean()),
        "com_speed": float(np.linalg.norm(vel.mean(axis=1), axis=-1).mean()),
        "final_mean_speed": float(np.linalg.norm(traj.vel[-1], axis=-1).mean()),
        "target_speed": float(traj.target_speed[-1]),
        "target_heading": target if moving else None,
        "n_agents": int(traj.pos.shape[1]),
        "duration": float((T - 1) * traj.dt),
    }
