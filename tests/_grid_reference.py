"""Independent lenslet-grid estimates for tests and benchmarks (SciPy / scikit-image only, none
of ``lightfield``'s code): microimage blobs and their intensity-weighted centroids, a lattice
from the blob centres' nearest-neighbour vectors, an analytic white image with known centres,
and the normalised cross-correlation of neighbouring perspective views."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage import measure


def blob_centres(white: np.ndarray, pitch: float, frac: float = 0.7) -> np.ndarray:
    """(m, 2) centres (column, row) of the whole microimages of a dark-subtracted white: pixels
    above ``frac`` of the local maximum (2 pitches: follows vignetting) form one blob per
    lenslet; intensity-weighted centroids of blobs of typical area off the image border."""
    img = ndimage.gaussian_filter(np.asarray(white, float), 1.0)
    env = ndimage.maximum_filter(img, size=int(2 * pitch) + 1)
    labels = measure.label(img > frac * env, connectivity=1)
    props = measure.regionprops(labels, intensity_image=img)
    area = np.median([p.area for p in props])
    h, w = img.shape
    out = [
        p.centroid_weighted[::-1]
        for p in props
        if 0.6 * area < p.area < 1.4 * area
        and min(p.bbox[:2]) > 0
        and p.bbox[2] < h
        and p.bbox[3] < w
    ]
    return np.asarray(out, float)


def lattice_from_points(pts: np.ndarray):
    """Affine lattice through blob centres: basis (2, 2) = [e_s, e_t] (px per lenslet), origin
    (2,), integer indices (m, 2) and residuals (m, 2) px. The basis starts as the median
    right/down nearest-neighbour vector; indices are rounded lattice coordinates."""
    _, j = cKDTree(pts).query(pts, k=5)
    vec = (pts[j[:, 1:]] - pts[:, None]).reshape(-1, 2)
    right = vec[(vec[:, 0] > 0) & (np.abs(vec[:, 1]) < 0.5 * vec[:, 0])]
    down = vec[(vec[:, 1] > 0) & (np.abs(vec[:, 0]) < 0.5 * vec[:, 1])]
    basis = np.stack([np.median(right, 0), np.median(down, 0)])
    p0 = pts[np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1))]
    st = np.rint((pts - p0) @ np.linalg.inv(basis))
    a = np.column_stack([st, np.ones(len(st))])
    coef = np.linalg.lstsq(a, pts, rcond=None)[0]
    return coef[:2], coef[2], st, pts - a @ coef


def disc_white(
    shape, origin, basis, n_s, n_t, *, radius, edge=0.6, transmission=None, envelope=None
):
    """Analytic white image of a rectangular array: lenslet (s, t) at origin + s·e_s + t·e_t
    (px) lights a disc of ``radius`` px with a tanh edge of width ``edge`` px, times its
    ``transmission`` (n_t, n_s) and the smooth ``envelope`` (H, W) (vignetting). Returns the
    image and the centres (n_t, n_s, 2)."""
    h, w = shape
    t, s = np.mgrid[0:n_t, 0:n_s]
    centres = origin + s[..., None] * basis[0] + t[..., None] * basis[1]
    rows, cols = np.mgrid[0:h, 0:w].astype(float)
    q = (np.stack([cols, rows], -1) - origin) @ np.linalg.inv(basis)
    img = np.zeros(shape)
    tr = np.ones((n_t, n_s)) if transmission is None else transmission
    for dt in (-1, 0, 1):
        for ds in (-1, 0, 1):
            si = np.rint(q[..., 0]).astype(int) + ds
            ti = np.rint(q[..., 1]).astype(int) + dt
            ok = (si >= 0) & (si < n_s) & (ti >= 0) & (ti < n_t)
            c = centres[ti.clip(0, n_t - 1), si.clip(0, n_s - 1)]
            r = np.hypot(cols - c[..., 0], rows - c[..., 1])
            img += (
                np.where(ok, tr[ti.clip(0, n_t - 1), si.clip(0, n_s - 1)], 0.0)
                * 0.5
                * (1.0 - np.tanh((r - radius) / edge))
            )
    return img * (1.0 if envelope is None else envelope), centres


def neighbour_ncc(views: np.ndarray, uv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """NCC over ``mask`` (T, S) of every pair of views (u, v), (u + 1, v) in ``views`` (k, T, S),
    each high-passed (minus its 3×3-lenslet mean: the scene's lenslet-scale detail, not the
    smooth shading that any grid reproduces)."""
    hp = np.stack([v - ndimage.uniform_filter(v, 3, mode="nearest") for v in views])
    out = []
    for i, (u, v) in enumerate(uv):
        j = np.flatnonzero((uv[:, 0] == u + 1) & (uv[:, 1] == v))
        if j.size:
            a, b = hp[i][mask], hp[j[0]][mask]
            a, b = a - a.mean(), b - b.mean()
            out.append(float(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b))))
    return np.asarray(out)
