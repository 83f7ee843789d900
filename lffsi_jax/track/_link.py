"""Linking particles into tracks, frame by frame, in the manner of Shake-The-Box.

Each track is predicted into the next frame by a polynomial through its last frames (a track
seen once is moved by the flow ``predictor``, or by the displacement of its established
neighbours); predictions and detections are then paired one-to-one by a global minimum-cost
assignment within the search radius (so crossing tracks do not swap). A track missing from up
to ``max_gap`` frames is bridged; unpaired detections start new tracks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import numpy as np
from scipy.interpolate import RegularGridInterpolator
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

from lffsi_jax._types import NumArray
from lffsi_jax.track._bin_guide import GUIDES
from lffsi_jax.track._bin_stats import STATISTICS, WEIGHTS
from lffsi_jax.track._consistency import drop_outliers
from lffsi_jax.track._robust import depth_weights
from lffsi_jax.track._tracks import Tracks
from lffsi_jax.track._velocity import extrapolate

Predictor = Callable[[np.ndarray], np.ndarray]


class TrackSettings(eqx.Module):
    """Linking and track-fit settings (lengths in mm, counts in frames).

    search_radius_mm: largest distance from a track's polynomial prediction to its next point.
    init_radius_mm: the same for a track seen once (its prediction is coarser).
    order: degree of the predicting polynomial; fit_frames: frames it is fitted to (≥ 4 in
        Shake-The-Box; fewer while a track is young, with the degree lowered to fit).
    max_gap: missing frames a track may be bridged over.
    min_length: tracks shorter than this are counted as ghosts and left out of the bins.
    neighbours: established tracks whose displacement moves a new particle (no predictor).
    half_window, velocity_order: the local fit of velocity and acceleration (±frames, degree).
    outlier_sigma: temporal consistency: a point farther than this many times the per-frame
        scatter from its track's polynomial (degree ``order``, over the whole track) is dropped
        (``_consistency.py``); 0: none dropped.
    max_sigma_ratio: precision gate: a particle whose fitted 1σ along some axis exceeds this
        many times the median 1σ of its frame's particles along that axis is not linked (a fit
        its views barely constrain: in the ring, mostly a depth several microlenses off);
        0: off (also where no 1σ is given).
    bin_weights, bin_statistic, max_chi2: the Eulerian bins (``bin_tracks``' ``weights``,
        ``statistic``, ``max_chi2``): ``"equal"`` or ``"inverse_variance"``; ``"mean"``,
        ``"median"`` or ``"linear"`` (a local linear fit at the bin centre, the default: it
        removes the gradient × offset bias of a bin's mean; RESULTS.md, "Linear bins"); the
        track-quality gate (0: off).
    robust_depth: the local velocity fits weight each point by a robust (Huber, then Tukey)
        fit of its track's depth over all its frames, scaled by its own 1σ and the track's own
        scatter (``_robust.py``): a point far off its track's depth counts little or nothing
        (off: on the ring the depth errors drift along a track rather than jump, RESULTS.md).
    median_test: the bins leave out a pair point whose velocity fails the normalised median
        test against its 8 nearest points of the same pair by more than this on some
        component (``_median_test.py``; 2: the test's usual level); 0: off.
    bin_guide: where a MART + PIV field is given (``reconstruct_tracks(flow=…)``), the
        components whose bins it guides from each point to its bin centre (``bin_tracks``'
        ``guided``, ``_bin_guide.py``): ``"uv"`` (the in-plane ones PIV resolves, the default),
        ``"uvw"`` or ``"none"`` (the tracks alone).
    """

    search_radius_mm: float = 0.3
    init_radius_mm: float = 0.8
    order: int = 2
    fit_frames: int = 4
    max_gap: int = 1
    min_length: int = 4
    neighbours: int = 8
    half_window: int = 2
    velocity_order: int = 2
    outlier_sigma: float = 0.0
    max_sigma_ratio: float = 0.0
    bin_weights: str = "equal"
    bin_statistic: str = "linear"
    max_chi2: float = 0.0
    robust_depth: bool = False
    median_test: float = 2.0
    bin_guide: str = "uv"

    def __check_init__(self):
        checks = (
            (self.search_radius_mm > 0, "search_radius_mm must be > 0 mm"),
            (self.init_radius_mm > 0, "init_radius_mm must be > 0 mm"),
            (self.order >= 0, "order must be ≥ 0"),
            (self.fit_frames >= 2, "fit_frames must be ≥ 2"),
            (self.max_gap >= 0, "max_gap must be ≥ 0 frames"),
            (self.min_length >= 2, "min_length must be ≥ 2 frames"),
            (self.neighbours >= 1, "neighbours must be ≥ 1"),
            (self.outlier_sigma >= 0, "outlier_sigma must be ≥ 0 (0: off)"),
            (self.max_sigma_ratio >= 0, "max_sigma_ratio must be ≥ 0 (0: off)"),
            (self.bin_weights in WEIGHTS, f"bin_weights must be one of {WEIGHTS}"),
            (self.bin_statistic in STATISTICS, f"bin_statistic must be one of {STATISTICS}"),
            (self.max_chi2 >= 0, "max_chi2 must be ≥ 0 (0: off)"),
            (isinstance(self.robust_depth, (bool, np.bool_)), "robust_depth must be a bool"),
            (self.median_test >= 0, "median_test must be ≥ 0 (0: off)"),
            (self.bin_guide in GUIDES, f"bin_guide must be one of {GUIDES}"),
            (self.half_window >= 1, "half_window must be ≥ 1 frame"),
            (
                1 <= self.velocity_order <= 2 * self.half_window,
                "velocity_order must lie in [1, 2 half_window]",
            ),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"track settings: {msg} (got {self})")


def field_predictor(field) -> Predictor:
    """Displacement (mm/frame) at any (N, 3) mm points, interpolated trilinearly in a
    ``flow.VectorField`` (its value at the nearest face outside the grid; 0 where not finite)."""
    axes = tuple(np.asarray(a, float) for a in (field.z, field.y, field.x))
    vel = np.asarray(field.velocity, float)
    vel = np.where(np.isfinite(vel), vel, 0.0)
    if not all(a.size >= 2 for a in axes):
        raise ValueError("a field predictor needs a grid of at least 2 vectors along each axis")
    interp = RegularGridInterpolator(axes, vel, bounds_error=False, fill_value=None)
    lo, hi = np.array([a[0] for a in axes]), np.array([a[-1] for a in axes])

    def predict(xyz: NumArray) -> np.ndarray:
        return interp(np.clip(np.asarray(xyz, float)[:, ::-1], lo, hi))

    return predict


def assign(cost_rows, cost_cols, cost, n_rows: int, n_cols: int) -> np.ndarray:
    """Globally cheapest one-to-one pairing of rows (tracks) and columns (detections) over the
    sparse edges ``(cost_rows, cost_cols)`` with costs in [0, 1]; leaving a row or a column
    unpaired costs 1. Returns (n_rows,) the paired column of each row, or -1."""
    e = len(cost)
    if e == 0:
        return np.full(n_rows, -1)
    # rows: tracks, then one stand-in per detection; columns: detections, then one per track.
    # track i — its stand-in column n_cols + i (cost 1); stand-in row n_rows + j — detection
    # j (cost 1); stand-in row n_rows + j — stand-in column n_cols + i for each edge (i, j)
    # (cost 0), so that a full matching always exists. All costs + 1: they stay explicit.
    ar_r, ar_c = np.arange(n_rows), np.arange(n_cols)
    rows = np.concatenate([cost_rows, ar_r, n_rows + ar_c, n_rows + cost_cols])
    cols = np.concatenate([cost_cols, n_cols + ar_r, ar_c, n_cols + cost_rows])
    w = np.concatenate([cost, np.ones(n_rows + n_cols), np.zeros(e)]) + 1.0
    size = n_rows + n_cols
    graph = csr_matrix((w, (rows, cols)), shape=(size, size))
    row, col = min_weight_full_bipartite_matching(graph)
    out = np.full(size, -1)
    out[row] = col
    out = out[:n_rows]
    return np.where(out < n_cols, out, -1)


def precise(sigma: NumArray, ratio: float) -> np.ndarray:
    """Mask (N,) of the particles whose 1σ ``sigma (N, 3)`` mm stays within ``ratio`` × the
    median over the particles, per axis (all where ``ratio`` is 0 or no σ is finite)."""
    sig = np.asarray(sigma, float)
    if ratio <= 0 or not np.isfinite(sig).any():
        return np.ones(len(sig), bool)
    med = np.nanmedian(sig, axis=0)
    return ~np.any(sig > ratio * med, axis=1)


class Linker:
    """Incremental Shake-The-Box linking over ``n_frames`` frames (the driver predicts with
    :meth:`predict`, refines the predictions in the new frame, then calls :meth:`step`)."""

    def __init__(self, n_frames: int, settings: TrackSettings, predictor=None):
        self.s, self.n_frames, self.predictor = settings, int(n_frames), predictor
        self.pos = np.full((64, self.n_frames, 3), np.nan)
        self.sig = np.full((64, self.n_frames, 3), np.nan)  # 1σ of each position, mm
        self.last = np.zeros(64, int)
        self.n = 0
        self.n_detected = np.zeros(self.n_frames, int)
        self.n_dropped = 0  # points dropped by the temporal consistency check

    def _start(self, t: int, xyz: NumArray, sig: NumArray) -> None:
        k = len(xyz)
        while self.n + k > len(self.pos):
            grow = np.full((len(self.pos), self.n_frames, 3), np.nan)
            self.pos, self.sig = np.concatenate([self.pos, grow]), np.concatenate([self.sig, grow])
            self.last = np.concatenate([self.last, np.zeros(len(grow), int)])
        self.pos[self.n : self.n + k, t] = xyz
        self.sig[self.n : self.n + k, t] = sig
        self.last[self.n : self.n + k] = t
        self.n += k

    def _flow(self, t: int) -> Predictor | None:
        p = self.predictor
        if p is None or callable(p):
            return p
        return p[min(t - 1, len(p) - 1)]

    def predict(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Active tracks at frame ``t``: (ids (M,), predicted positions (M, 3) mm, search
        radii (M,) mm, young (M,) bool: seen once, so predicted by the flow only)."""
        s = self.s
        ids = np.flatnonzero(t - self.last[: self.n] <= s.max_gap + 1)
        lo = max(0, t - s.fit_frames - s.max_gap)
        window = np.full((len(ids), s.fit_frames + s.max_gap, 3), np.nan)
        window[:, window.shape[1] - (t - lo) :] = self.pos[ids, lo:t]
        pred, count = extrapolate(window, np.ones(len(ids)), s.order)
        young = count == 1
        if young.any():
            last = self.pos[ids[young], self.last[ids[young]]]
            steps = (t - self.last[ids[young]])[:, None]
            flow = self._flow(t)
            if flow is not None:
                disp = np.asarray(flow(last), float).reshape(-1, 3)
            else:  # the displacement of the nearest established tracks seen at t - 1
                est = ~young & (self.last[ids] == t - 1)
                disp = np.zeros_like(last)
                if est.any():
                    p0 = self.pos[ids[est], t - 1]
                    d = pred[est] - p0
                    k = min(s.neighbours, int(est.sum()))
                    _, nn = cKDTree(p0).query(last, k=k)
                    disp = np.median(d[nn.reshape(len(last), k)], axis=1)
            pred[young] = last + steps * disp
        radius = np.where(young, s.init_radius_mm, s.search_radius_mm)
        return ids, pred, radius, young

    def step(self, t: int, xyz: NumArray, prediction=None, sigma: NumArray | None = None) -> None:
        """Link the detections ``xyz`` (N, 3) mm of frame ``t`` (frames in order from 0), with
        their optional 1σ ``sigma`` (N, 3) mm."""
        xyz = np.asarray(xyz, float).reshape(-1, 3)
        sig = np.full_like(xyz, np.nan) if sigma is None else np.asarray(sigma, float)
        keep = precise(sig, self.s.max_sigma_ratio)
        xyz, sig = xyz[keep], sig[keep]
        self.n_detected[t] = len(xyz)
        if t == 0 or self.n == 0 or len(xyz) == 0:
            self._start(t, xyz, sig)
            return
        ids, pred, radius, _ = prediction if prediction is not None else self.predict(t)
        if len(ids) == 0:
            self._start(t, xyz, sig)
            return
        edges = cKDTree(pred).sparse_distance_matrix(
            cKDTree(xyz), float(radius.max()), output_type="ndarray"
        )
        i, j, d = edges["i"], edges["j"], edges["v"]
        keep = d <= radius[i]
        i, j, d = i[keep], j[keep], d[keep]
        match = assign(i, j, d / radius[i], len(ids), len(xyz))
        hit = match >= 0
        self.pos[ids[hit], t] = xyz[match[hit]]
        self.sig[ids[hit], t] = sig[match[hit]]
        self.last[ids[hit]] = t
        free = np.ones(len(xyz), bool)
        free[match[hit]] = False
        self._start(t, xyz[free], sig[free])

    def tracks(self) -> Tracks:
        """The tracks of two or more frames (single detections are counted as unmatched)."""
        s = self.s
        pos, n_det = self.pos[: self.n].copy(), self.n_detected.copy()
        pos, self.n_dropped = drop_outliers(pos, s.order, s.outlier_sigma)
        sig = np.where(np.isfinite(pos), self.sig[: self.n], np.nan)
        sig = sig if np.isfinite(sig).any() else None
        wt = depth_weights(pos, sig, s.order) if s.robust_depth else None
        return Tracks(pos, n_det, s.half_window, s.velocity_order, sig, wt).select(2)


def link_tracks(
    positions: Sequence[np.ndarray],
    settings: TrackSettings | None = None,
    *,
    predictor: Predictor | Sequence[Predictor] | None = None,
    sigmas: Sequence[np.ndarray] | None = None,
) -> Tracks:
    """Tracks through the particle positions of a sequence.

    Args:
        positions: one (N_t, 3) array per frame, mm (N_t may differ from frame to frame).
        settings: :class:`TrackSettings` (default: its defaults).
        predictor: displacement (mm/frame) at (N, 3) mm points for particles seen once, e.g.
            :func:`field_predictor` of the MART + PIV field; or one such callable per frame pair.
            None: the displacement of the nearest established tracks.
        sigmas: optional 1σ (N_t, 3) mm of each frame's positions (kept in ``Tracks.sigma``).

    Returns:
        :class:`Tracks` of two or more frames (``n_detected`` counts every particle).
    """
    settings = settings or TrackSettings()
    pts = []
    for t, p in enumerate(positions):
        a = np.asarray(p, float)
        if a.ndim != 2 or a.shape[1] != 3 or not np.all(np.isfinite(a)):
            raise ValueError(
                f"positions of frame {t} must be a finite (N, 3) array (x, y, z mm), got "
                f"shape {a.shape}"
            )
        pts.append(a)
    if len(pts) < 2:
        raise ValueError(f"tracking needs at least two frames, got {len(pts)}")
    if sigmas is not None and [np.shape(s) for s in sigmas] != [p.shape for p in pts]:
        raise ValueError("sigmas must hold one (N_t, 3) array per frame, shaped as positions")
    link = Linker(len(pts), settings, predictor)
    for t, p in enumerate(pts):
        link.step(t, p, sigma=None if sigmas is None else sigmas[t])
    return link.tracks()
