"""The lenslet grid: where every microimage centre lies on the sensor.

Coordinates. Pixel coordinates are (column, row) with pixel (0, 0)'s centre at (0, 0), as in
``optics.Camera.sensor_to_pixel``. Lenslet (s, t): integer column s and row t. Continuous lenslet
coordinates (s_c, t_c) are those of ``optics.Lattice.fractional_index``: s_c = x/pitch, t_c =
y/row_spacing in the lattice frame, so lenslet (s, t) sits at (s + shift(t), t) with shift = 0 for
a rectangular lattice and shift(t) = 0.5·(t mod 2) − 0.25 for a hexagonal one (odd rows half a
pitch to the right of even rows). The lattice model is affine in these coordinates:

    pixel(s_c, t_c) = origin + s_c·basis[0] + t_c·basis[1]

(``basis[0]``: one pitch along a row, ``basis[1]``: one row spacing, both in pixels).

Lenslet status (``LensletGrid.status``, int8 codes indexing :data:`STATUS`): ``ok``; ``dim``
(< 75 % of the light of its neighbours: dust, a dim lenslet); ``missing`` (< 25 %: a dead lenslet,
opaque dust); ``edge`` (its microimage leaves the sensor); ``dark`` (unlit like its neighbours:
vignetted or outside the main lens's image).
"""

from __future__ import annotations

from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float, Int

from lffsi_jax.io._atomic import atomic_write

LATTICE_KINDS = ("rectangular", "hexagonal")
STATUS = ("ok", "dim", "missing", "edge", "dark")  # LensletGrid.status codes 0…4
_FORMAT = "lffsi_jax.lenslet_grid/1"


def row_shift(kind: str, t):
    """Continuous-s offset of row ``t``: 0 (rectangular) or 0.5·(t mod 2) − 0.25 (hexagonal)."""
    t = jnp.asarray(t)
    if kind == "hexagonal":
        return 0.5 * jnp.mod(jnp.round(t), 2.0) - 0.25
    return jnp.zeros_like(t, dtype=float)


class LensletGrid(eqx.Module):
    """Microimage centres of an ``n_s × n_t`` lenslet array on a sensor.

    Attributes:
        kind: ``"rectangular"`` or ``"hexagonal"`` (static).
        image_shape: (height, width) of the image the grid was fitted to, px (static).
        origin: pixel position of continuous lenslet coordinates (0, 0), shape (2,), px.
        basis: ``[[e_s], [e_t]]``, pixel step per unit s_c and per unit t_c, shape (2, 2), px.
        centers: microimage centres (column, row), shape (n_t, n_s, 2), px. ``fit_grid`` returns
            the lattice-model centres (``model_centers()``) unless asked for per-lens centres.
        valid: lenslets whose microimage lies fully on the sensor and is lit, shape (n_t, n_s).
        residual: measured centre − lattice model, shape (n_t, n_s, 2), px (0 where unmeasured).
        status: per-lenslet code into :data:`STATUS`, shape (n_t, n_s), int8 (default: ``ok``
            where valid, ``dark`` elsewhere).
    """

    kind: str = eqx.field(static=True)
    image_shape: tuple[int, int] = eqx.field(static=True)
    origin: Float[ArrayLike, "2"]
    basis: Float[ArrayLike, "2 2"]
    centers: Float[ArrayLike, "n_t n_s 2"]
    valid: Bool[ArrayLike, "n_t n_s"]
    residual: Float[ArrayLike, "n_t n_s 2"]
    status: Int[ArrayLike, "n_t n_s"]

    def __init__(
        self,
        kind,
        image_shape,
        origin,
        basis,
        centers=None,
        valid=None,
        residual=None,
        status=None,
        *,
        n_s: int | None = None,
        n_t: int | None = None,
    ):
        if kind not in LATTICE_KINDS:
            raise ValueError(f"lattice kind must be one of {LATTICE_KINDS}, got {kind!r}")
        self.kind = kind
        self.image_shape = (int(image_shape[0]), int(image_shape[1]))
        self.origin = jnp.asarray(origin, dtype=jnp.float32).reshape(2)
        self.basis = jnp.asarray(basis, dtype=jnp.float32).reshape(2, 2)
        if centers is None:
            if n_s is None or n_t is None:
                raise ValueError("give either centers or n_s and n_t")
            centers = _model(kind, self.origin, self.basis, int(n_s), int(n_t))
        self.centers = jnp.asarray(centers, dtype=jnp.float32)
        if self.centers.ndim != 3 or self.centers.shape[-1] != 2:
            raise ValueError(f"centers must have shape (n_t, n_s, 2), got {self.centers.shape}")
        shape = self.centers.shape[:2]
        self.valid = jnp.ones(shape, bool) if valid is None else jnp.asarray(valid, dtype=bool)
        self.residual = (
            jnp.zeros((*shape, 2), jnp.float32)
            if residual is None
            else jnp.asarray(residual, dtype=jnp.float32)
        )
        if status is None:
            status = jnp.where(self.valid, 0, STATUS.index("dark"))
        self.status = jnp.asarray(status, dtype=jnp.int8)
        if self.status.shape != shape:
            raise ValueError(f"status must have shape {shape} (n_t, n_s), got {self.status.shape}")

    # ---- sizes -----------------------------------------------------------------------------
    @property
    def n_t(self) -> int:
        return self.centers.shape[0]

    @property
    def n_s(self) -> int:
        return self.centers.shape[1]

    @property
    def pitch_px(self) -> Float[ArrayLike, ""]:
        """Microimage pitch along a row, px."""
        return jnp.linalg.norm(self.basis[0])

    @property
    def row_spacing_px(self) -> Float[ArrayLike, ""]:
        """Distance between rows of microimages, px."""
        return (
            jnp.abs(self.basis[0, 0] * self.basis[1, 1] - self.basis[0, 1] * self.basis[1, 0])
            / self.pitch_px
        )

    @property
    def rotation(self) -> Float[ArrayLike, ""]:
        """Angle of the lattice rows from the sensor's x (column) axis, rad (+ = towards +row)."""
        return jnp.arctan2(self.basis[0, 1], self.basis[0, 0])

    def status_counts(self) -> dict[str, int]:
        """Number of lenslets of each status, e.g. ``{"ok": 13900, "dim": 3, ...}``."""
        codes = np.asarray(self.status)
        return {name: int(np.sum(codes == i)) for i, name in enumerate(STATUS)}

    # ---- coordinate conversions ------------------------------------------------------------
    def continuous_index(self, s, t) -> Float[ArrayLike, "... 2"]:
        """Continuous lenslet coordinates (s_c, t_c) of integer (or float) lenslet indices."""
        s, t = jnp.asarray(s, jnp.float32), jnp.asarray(t, jnp.float32)
        return jnp.stack([s + row_shift(self.kind, t), t], axis=-1)

    def to_pixel(self, st: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "... 2"]:
        """Continuous lenslet coordinates (s_c, t_c) → lattice-model pixel coords (column, row)."""
        st = jnp.asarray(st, jnp.float32)
        return st @ self.basis + jnp.reshape(self.origin, (1,) * (st.ndim - 1) + (2,))

    def to_st(self, px: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "... 2"]:
        """Pixel coordinates (column, row) → continuous lenslet coordinates (s_c, t_c)."""
        px = jnp.asarray(px, jnp.float32)
        return (px - jnp.reshape(self.origin, (1,) * (px.ndim - 1) + (2,))) @ jnp.linalg.inv(
            self.basis
        )

    def lenslet_pixel(self, s, t) -> Float[ArrayLike, "... 2"]:
        """Lattice-model microimage centre of lenslet (s, t), px."""
        return self.to_pixel(self.continuous_index(s, t))

    def nearest_lenslet(self, px: Float[ArrayLike, "... 2"]):
        """Integer (s, t) of the lenslet whose model centre is nearest ``px``,
        and whether it is in the grid."""
        st = self.to_st(px)
        t = jnp.round(st[..., 1])
        if self.kind == "hexagonal":  # the nearest of the two candidate rows
            cands = []
            for tc in (jnp.floor(st[..., 1]), jnp.floor(st[..., 1]) + 1.0):
                sc = jnp.round(st[..., 0] - row_shift(self.kind, tc))
                d = self.lenslet_pixel(sc, tc) - px
                cands.append((sc, tc, jnp.sum(d * d, axis=-1)))
            first = cands[0][2] <= cands[1][2]
            s = jnp.where(first, cands[0][0], cands[1][0])
            t = jnp.where(first, cands[0][1], cands[1][1])
        else:
            s = jnp.round(st[..., 0])
        inside = (s >= 0) & (s < self.n_s) & (t >= 0) & (t < self.n_t)
        return jnp.stack([s, t], axis=-1).astype(jnp.int32), inside

    def st_coords(self) -> Float[ArrayLike, "n_t n_s 2"]:
        """Continuous lenslet coordinates of every lenslet of the grid."""
        t, s = jnp.meshgrid(jnp.arange(self.n_t), jnp.arange(self.n_s), indexing="ij")
        return self.continuous_index(s, t)

    def model_centers(self) -> Float[ArrayLike, "n_t n_s 2"]:
        """Microimage centres regenerated from the lattice model (origin, basis), px."""
        return _model(self.kind, self.origin, self.basis, self.n_s, self.n_t)


def _model(kind, origin, basis, n_s, n_t):
    t, s = jnp.meshgrid(
        jnp.arange(n_t, dtype=jnp.float32), jnp.arange(n_s, dtype=jnp.float32), indexing="ij"
    )
    st = jnp.stack([s + row_shift(kind, t), t], axis=-1)
    return st @ basis + jnp.reshape(origin, (1, 1, 2))


# ---- persistence ---------------------------------------------------------------------------
def grid_to_arrays(grid: LensletGrid, prefix: str = "grid/") -> dict[str, np.ndarray]:
    """The grid as a flat dict of NumPy arrays (keys start with ``prefix``), to embed in an npz."""
    return {
        f"{prefix}format": np.array(_FORMAT),
        f"{prefix}kind": np.array(grid.kind),
        f"{prefix}image_shape": np.array(grid.image_shape, dtype=np.int64),
        f"{prefix}origin": np.asarray(grid.origin),
        f"{prefix}basis": np.asarray(grid.basis),
        f"{prefix}centers": np.asarray(grid.centers),
        f"{prefix}valid": np.asarray(grid.valid),
        f"{prefix}residual": np.asarray(grid.residual),
        f"{prefix}status": np.asarray(grid.status),
    }


def grid_from_arrays(arrays, prefix: str = "grid/", *, source: str = "arrays") -> LensletGrid:
    """Inverse of :func:`grid_to_arrays`; ``arrays`` is a dict or an open ``np.load`` npz.
    ``status`` is optional (files written before it existed: ``ok`` where valid, else ``dark``)."""
    keys = ("format", "kind", "image_shape", "origin", "basis", "centers", "valid", "residual")
    missing = [k for k in keys if f"{prefix}{k}" not in arrays]
    if missing:
        raise ValueError(
            f"{source}: not a lenslet grid (missing {', '.join(prefix + k for k in missing)})"
        )
    if str(arrays[f"{prefix}format"]) != _FORMAT:
        raise ValueError(
            f"{source}: unknown grid format {arrays[f'{prefix}format']!s} (expected {_FORMAT})"
        )
    g = {k: np.asarray(arrays[f"{prefix}{k}"]) for k in keys[1:]}
    status = np.asarray(arrays[f"{prefix}status"]) if f"{prefix}status" in arrays else None
    if status is not None and (
        status.shape != g["valid"].shape
        or status.min(initial=0) < 0
        or status.max(initial=0) >= len(STATUS)
    ):
        raise ValueError(
            f"{source}: {prefix}status must hold codes 0…{len(STATUS) - 1} of shape "
            f"{g['valid'].shape}, got shape {status.shape}"
        )
    return LensletGrid(
        str(g["kind"]),
        tuple(int(v) for v in g["image_shape"]),
        g["origin"],
        g["basis"],
        g["centers"],
        g["valid"],
        g["residual"],
        status,
    )


def save_grid(grid: LensletGrid, path: str | Path) -> Path:
    """Write the grid to an ``.npz`` atomically (temporary file in the same folder, then rename)."""
    return atomic_write(path, lambda tmp: np.savez(tmp, **grid_to_arrays(grid)), suffix=".npz")


def load_grid(path: str | Path) -> LensletGrid:
    """Read a grid written by :func:`save_grid`, or the grid embedded in a calibration ``.npz``
    (keys ``grid/...`` as written by :func:`grid_to_arrays`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return grid_from_arrays(z, source=str(path))
    except (OSError, ValueError) as err:
        if str(path) in str(err):
            raise
        raise ValueError(f"{path}: cannot read a lenslet grid ({err})") from None
