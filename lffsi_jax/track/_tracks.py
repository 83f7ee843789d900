"""Particle tracks over a sequence: positions with gaps, the derivatives of a local polynomial
fit, and the statistics a PTV user expects (track lengths, unmatched and ghost fractions)."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.track._velocity import local_fit, velocity_variance


class Tracks(eqx.Module):
    """Tracks of one sequence (NumPy arrays: track counts vary from sequence to sequence).

    position: (n_tracks, n_frames, 3) mm, NaN where a track is absent.
    n_detected: (n_frames,) particles found per frame (linked or not).
    half_window, order: the local polynomial fit behind :meth:`velocity` (frames, degree).
    sigma: optional (n_tracks, n_frames, 3) 1σ uncertainty of each position (the particle fit's),
        mm, NaN where absent; None: unknown.
    weight: optional (n_tracks, n_frames) sample weights of the local fits in [0, 1] (a robust
        track fit's, ``_robust.depth_weights``: 0 leaves a point out); None: all 1.
    """

    position: NumArray
    n_detected: NumArray
    half_window: int = eqx.field(static=True, default=2)
    order: int = eqx.field(static=True, default=2)
    sigma: NumArray | None = None
    weight: NumArray | None = None

    def __check_init__(self):
        p = self.position
        if p.ndim != 3 or p.shape[2] != 3:
            raise ValueError(f"track positions must be (n_tracks, n_frames, 3) mm, got {p.shape}")
        if self.n_detected.shape != (p.shape[1],):
            raise ValueError(
                f"n_detected must hold one count per frame ({p.shape[1]}), "
                f"got {self.n_detected.shape}"
            )
        if self.sigma is not None and self.sigma.shape != p.shape:
            raise ValueError(
                f"track sigma must have the positions' shape {p.shape}, got {self.sigma.shape}"
            )
        if self.weight is not None and self.weight.shape != p.shape[:2]:
            raise ValueError(
                f"track weights must be (n_tracks, n_frames) {p.shape[:2]}, got {self.weight.shape}"
            )

    @property
    def n_tracks(self) -> int:
        return self.position.shape[0]

    @property
    def n_frames(self) -> int:
        return self.position.shape[1]

    @property
    def present(self) -> np.ndarray:
        """(n_tracks, n_frames) bool: the track has a position in the frame."""
        return np.all(np.isfinite(self.position), axis=-1)

    def lengths(self) -> np.ndarray:
        """(n_tracks,) frames from each track's first to its last position (gaps included)."""
        pr = self.present
        first = np.argmax(pr, axis=1)
        last = self.n_frames - 1 - np.argmax(pr[:, ::-1], axis=1)
        return np.where(pr.any(1), last - first + 1, 0)

    def derivatives(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fitted position (mm), velocity (mm/frame) and acceleration (mm/frame²) of every
        point, each (n_tracks, n_frames, 3), NaN where absent or too short to fit."""
        return local_fit(
            self.position,
            np.arange(self.n_frames),
            half_window=self.half_window,
            order=self.order,
            weight=self.weight,
        )

    def velocity(self) -> np.ndarray:
        """(n_tracks, n_frames, 3) mm/frame."""
        return self.derivatives()[1]

    def acceleration(self) -> np.ndarray:
        """(n_tracks, n_frames, 3) mm/frame²."""
        return self.derivatives()[2]

    def pair_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Position (mm) and velocity (mm/frame) of every track half-way between consecutive
        frames, each (n_tracks, n_frames - 1, 3): the fit at t + ½ (NaN unless the track is at
        both frames) — the track's counterpart of a PIV vector of the pair (t, t + 1)."""
        p, v, _ = local_fit(
            self.position,
            np.arange(self.n_frames - 1) + 0.5,
            half_window=self.half_window,
            order=self.order,
            weight=self.weight,
        )
        return p, v

    def pair_variance(self) -> np.ndarray:
        """(n_tracks, n_frames - 1, 3) variance (mm/frame)² of the :meth:`pair_points`
        velocities, propagated from :attr:`sigma` (ValueError where it is None)."""
        if self.sigma is None:
            raise ValueError(
                "these tracks carry no position uncertainty (sigma): link them with sigmas= "
                "(link_tracks) or from reconstruct_tracks, or bin with weights='equal'"
            )
        return velocity_variance(
            self.position,
            self.sigma,
            np.arange(self.n_frames - 1) + 0.5,
            half_window=self.half_window,
            order=self.order,
            weight=self.weight,
        )

    def select(self, min_length: int) -> Tracks:
        """The tracks at least ``min_length`` frames long."""
        return self.subset(self.lengths() >= min_length)

    def subset(self, keep: NumArray) -> Tracks:
        """The tracks ``keep`` (mask or indices over tracks)."""
        sig = None if self.sigma is None else self.sigma[keep]
        wt = None if self.weight is None else self.weight[keep]
        return Tracks(self.position[keep], self.n_detected, self.half_window, self.order, sig, wt)

    def statistics(self, min_length: int) -> dict:
        """Track counts and lengths; ``unmatched_fraction``: detections in no track of two or more
        frames; ``ghost_fraction``: tracks shorter than ``min_length`` frames (likely ghosts)."""
        lengths = self.lengths()
        linked = lengths >= 2
        points = int(self.present[linked].sum())
        detected = int(self.n_detected.sum())
        n_linked, n_long = int(linked.sum()), int((linked & (lengths >= min_length)).sum())
        return {
            "n_tracks": n_linked,
            "n_long_tracks": n_long,
            "mean_length": float(lengths[linked].mean()) if n_linked else 0.0,
            "max_length": int(lengths.max(initial=0)),
            "length_histogram": np.bincount(lengths, minlength=self.n_frames + 1)[1:].tolist(),
            "unmatched_fraction": 1.0 - points / detected if detected else 0.0,
            "ghost_fraction": (n_linked - n_long) / n_linked if n_linked else 0.0,
            "min_length": int(min_length),
        }
