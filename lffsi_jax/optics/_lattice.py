"""Microlens lattices (rectangular and hexagonal) as frozen pytrees.

Lenslet ``(s, t)``: column s along x, row t along y. A hexagonal lattice has horizontal
rows spaced ``pitch·√3/2`` with odd rows shifted by ``pitch/2`` (pointy-top cells).
Positions are in mm in the plane of the array, relative to the optical axis.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

LATTICES = ("rectangular", "hexagonal")
SQRT3_2 = 0.8660254037844386


def along_last(vec, like):
    """Reshape a (k,) vector to broadcast against the trailing axis of ``like`` (explicit ranks)."""
    return jnp.reshape(vec, (1,) * (jnp.ndim(like) - 1) + (-1,))


class Lattice(eqx.Module):
    """A lattice of ``n_s × n_t`` lenslets.

    Attributes:
        kind: ``"rectangular"`` or ``"hexagonal"`` (static).
        n_s, n_t: number of columns and rows (static).
        pitch: centre-to-centre distance of neighbours, mm.
        rotation: rotation of the lattice about the optical axis, rad.
        offset: position of the array centre relative to the optical axis, mm, shape (2,).
        jitter: optional per-lenslet displacement of each lenslet's optical centre from its
            lattice position (decentred lenslets; the cells, their apertures, stay on the
            lattice), array-plane (x, y) mm, shape (n_t, n_s, 2). ``None`` (the default) is a
            perfect array at no cost.
        transmission: optional per-lenslet transmission (1 = nominal, 0 = missing lenslet),
            shape (n_t, n_s); ``None`` = all 1. The renderers weight each ray by it.
    """

    kind: str = eqx.field(static=True)
    n_s: int = eqx.field(static=True)
    n_t: int = eqx.field(static=True)
    pitch: Float[ArrayLike, ""]
    rotation: Float[ArrayLike, ""]
    offset: Float[ArrayLike, "2"]
    jitter: Float[ArrayLike, "n_t n_s 2"] | None = None
    transmission: Float[ArrayLike, "n_t n_s"] | None = None

    def __init__(
        self,
        kind,
        n_s,
        n_t,
        pitch,
        rotation=0.0,
        offset=(0.0, 0.0),
        *,
        jitter=None,
        transmission=None,
    ):
        if kind not in LATTICES:
            raise ValueError(f"lattice must be one of {LATTICES}, got {kind!r}")
        if int(n_s) < 1 or int(n_t) < 1:
            raise ValueError(f"lattice needs at least one lenslet, got n_s={n_s}, n_t={n_t}")
        self.kind = kind
        self.n_s, self.n_t = int(n_s), int(n_t)
        self.pitch = jnp.asarray(pitch, dtype=float)
        self.rotation = jnp.asarray(rotation, dtype=float)
        self.offset = jnp.asarray(offset, dtype=float).reshape(2)
        self.jitter = None if jitter is None else jnp.asarray(jitter, dtype=float)
        self.transmission = None if transmission is None else jnp.asarray(transmission, dtype=float)
        for name, value, shape in (
            ("jitter", self.jitter, (self.n_t, self.n_s, 2)),
            ("transmission", self.transmission, (self.n_t, self.n_s)),
        ):
            if value is not None and value.shape != shape:
                raise ValueError(
                    f"lattice {name} must have shape {shape} (one entry per lenslet, "
                    f"rows first), got {value.shape}"
                )

    def replace(self, **changes) -> Lattice:
        """The same lattice with some constructor arguments changed (e.g. ``jitter``,
        ``transmission``, ``rotation``); the shapes are checked again."""
        args = dict(
            kind=self.kind,
            n_s=self.n_s,
            n_t=self.n_t,
            pitch=self.pitch,
            rotation=self.rotation,
            offset=self.offset,
            jitter=self.jitter,
            transmission=self.transmission,
        )
        unknown = set(changes) - set(args)
        if unknown:
            raise ValueError(
                f"Lattice.replace: unknown argument(s) {sorted(unknown)}; use {sorted(args)}"
            )
        args.update(changes)
        return Lattice(**args)

    @property
    def row_spacing(self) -> Float[ArrayLike, ""]:
        """Distance between rows, mm."""
        return self.pitch * (SQRT3_2 if self.kind == "hexagonal" else 1.0)

    def _rot(self):
        c, s = jnp.cos(self.rotation), jnp.sin(self.rotation)
        return jnp.array([[c, -s], [s, c]], dtype=self.pitch.dtype)

    # ---- component-form cores: separate x and y arrays vectorise far better on XLA:CPU ------
    def rotate_xy(self, x, y):
        """Lattice frame → array plane (rotation only)."""
        c, s = jnp.cos(self.rotation), jnp.sin(self.rotation)
        return c * x - s * y, s * x + c * y

    def unrotate_xy(self, x, y):
        """Array plane → lattice frame (rotation only)."""
        c, s = jnp.cos(self.rotation), jnp.sin(self.rotation)
        return c * x + s * y, -s * x + c * y

    def _row_shift(self, t):
        return 0.5 * jnp.mod(jnp.round(t), 2.0) - 0.25 if self.kind == "hexagonal" else 0.0

    def cell_center_xy(self, s, t):
        """Centre (x, y) of lenslet (s, t)'s cell, mm: its lattice position, without jitter."""
        s = jnp.asarray(s, dtype=self.pitch.dtype)
        t = jnp.asarray(t, dtype=self.pitch.dtype)
        lx = (s - (self.n_s - 1) / 2 + self._row_shift(t)) * self.pitch
        ly = (t - (self.n_t - 1) / 2) * self.row_spacing
        x, y = self.rotate_xy(lx, ly)
        return x + self.offset[0], y + self.offset[1]

    def position_xy(self, s, t):
        """Array-plane position (x, y) of lenslet (s, t)'s optical centre (float indices ok), mm."""
        x, y = self.cell_center_xy(s, t)
        if self.jitter is not None:
            x = x + self.lenslet_value(self.jitter[..., 0], s, t)
            y = y + self.lenslet_value(self.jitter[..., 1], s, t)
        return x, y

    def lenslet_value(self, values: Float[ArrayLike, "n_t n_s"], s, t) -> Float[ArrayLike, "..."]:
        """Per-lenslet ``values`` at lenslets (s, t) (rounded, clipped to the array)."""
        si = jnp.clip(jnp.round(s), 0, self.n_s - 1).astype(jnp.int32)
        ti = jnp.clip(jnp.round(t), 0, self.n_t - 1).astype(jnp.int32)
        return values[ti, si]

    def fractional_xy(self, x, y):
        """Continuous lattice coordinates (s, t) of array-plane points, see ``fractional_index``."""
        lx, ly = self.unrotate_xy(x - self.offset[0], y - self.offset[1])
        return lx / self.pitch + (self.n_s - 1) / 2, ly / self.row_spacing + (self.n_t - 1) / 2

    def nearest_xy(self, x, y):
        """Lenslet whose cell holds array-plane points: ``(s, t, centre_x, centre_y, inside)``;
        the centre is its optical centre (with ``jitter``, displaced from the cell's centre)."""
        s, t = self._nearest_nominal(x, y)
        inside = (s >= 0) & (s <= self.n_s - 1) & (t >= 0) & (t <= self.n_t - 1)
        cx, cy = self.position_xy(s, t)
        return s, t, cx, cy, inside

    def nearest_two_xy(self, x, y):
        """The nearest and second-nearest optical centres among the lenslet whose cell holds the
        points and its eight index neighbours: ``(s1, t1, d1, s2, t2, d2)``, d in mm (exact while
        the jitter stays below a quarter pitch)."""
        s, t = self._nearest_nominal(x, y)
        inf = jnp.full(jnp.shape(x), jnp.inf, dtype=self.pitch.dtype)
        first, second = (inf, s, t), (inf, s, t)
        for ds in (-1.0, 0.0, 1.0):
            for dt in (-1.0, 0.0, 1.0):
                cx, cy = self.position_xy(s + ds, t + dt)
                cand = ((x - cx) ** 2 + (y - cy) ** 2, s + ds, t + dt)
                closer, runner_up = cand[0] < first[0], cand[0] < second[0]
                second = tuple(
                    jnp.where(closer, f, jnp.where(runner_up, c, o))
                    for f, c, o in zip(first, cand, second, strict=True)
                )
                first = tuple(jnp.where(closer, c, f) for c, f in zip(cand, first, strict=True))
        return first[1], first[2], jnp.sqrt(first[0]), second[1], second[2], jnp.sqrt(second[0])

    def _nearest_nominal(self, x, y):
        fs, ft = self.fractional_xy(x, y)
        if self.kind == "rectangular":
            s, t = jnp.round(fs), jnp.round(ft)
        else:
            t0 = jnp.floor(ft)
            t1 = t0 + 1.0
            s0 = jnp.round(fs - self._row_shift(t0))
            s1 = jnp.round(fs - self._row_shift(t1))
            # distances in lattice units (rows are √3/2 pitch apart)
            d0 = (fs - s0 - self._row_shift(t0)) ** 2 + (SQRT3_2 * (ft - t0)) ** 2
            d1 = (fs - s1 - self._row_shift(t1)) ** 2 + (SQRT3_2 * (ft - t1)) ** 2
            first = d0 <= d1
            s, t = jnp.where(first, s0, s1), jnp.where(first, t0, t1)
        return s, t

    def sample_cell_xy(self, u0, u1, u2):
        """Variates uniform in [0, 1) → a uniform point of a lenslet cell, (dx, dy) mm from centre.

        Rectangular cells use ``u0, u1``; hexagonal cells pick one of the three rhombi that tile
        the hexagon with ``u2``.
        """
        if self.kind == "rectangular":
            lx, ly = (u0 - 0.5) * self.pitch, (u1 - 0.5) * self.pitch
        else:
            r = self.pitch / jnp.sqrt(3.0)
            k = jnp.floor(u2 * 3.0).clip(0, 2)
            a0 = jnp.deg2rad(30.0 + 120.0 * k)
            a1 = a0 + jnp.deg2rad(120.0)
            lx = r * (u0 * jnp.cos(a0) + u1 * jnp.cos(a1))
            ly = r * (u0 * jnp.sin(a0) + u1 * jnp.sin(a1))
        return self.rotate_xy(lx, ly)

    # ---- vector API: trailing axis of size 2 ------------------------------------------------
    def to_array_frame(self, local: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "... 2"]:
        """Rotate lattice-frame vectors into the array plane."""
        return jnp.stack(self.rotate_xy(local[..., 0], local[..., 1]), axis=-1)

    def to_lattice_frame(self, v: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "... 2"]:
        """Inverse of ``to_array_frame``."""
        return jnp.stack(self.unrotate_xy(v[..., 0], v[..., 1]), axis=-1)

    def position(self, s, t) -> Float[ArrayLike, "... 2"]:
        """Array-plane position of lenslet (s, t), mm."""
        return jnp.stack(self.position_xy(s, t), axis=-1)

    def centers(self) -> Float[ArrayLike, "n_t n_s 2"]:
        """Centres of all lenslets, mm."""
        t, s = jnp.meshgrid(jnp.arange(self.n_t), jnp.arange(self.n_s), indexing="ij")
        return self.position(s, t)

    def fractional_index(self, xy: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "... 2"]:
        """Continuous (s, t) coordinates of array-plane points ``xy`` (mm): x / pitch and
        y / row spacing in the lattice frame, with lenslet (0, 0) at (0, 0).

        For a hexagonal array this is the rectangular (s, t) grid that perspective views are
        resampled onto (the half-pitch row shift is removed by the resampling).
        """
        xy = jnp.asarray(xy)
        return jnp.stack(self.fractional_xy(xy[..., 0], xy[..., 1]), axis=-1)

    def nearest(
        self, xy: Float[ArrayLike, "... 2"]
    ) -> tuple[Int[ArrayLike, "... 2"], Float[ArrayLike, "... 2"], Array]:
        """Nearest lenslet to points ``xy`` (mm).

        Returns ``(index, centre, inside)``: integer ``(s, t)`` index, the lenslet centre in
        mm, and whether the point's nearest lenslet belongs to the array.
        """
        xy = jnp.asarray(xy)
        s, t, cx, cy, inside = self.nearest_xy(xy[..., 0], xy[..., 1])
        return jnp.stack([s, t], axis=-1).astype(jnp.int32), jnp.stack([cx, cy], axis=-1), inside

    def cell_vertices(self) -> Float[ArrayLike, "k 2"]:
        """Vertices of the lenslet's Voronoi cell around its centre (lattice frame rotated), mm."""
        if self.kind == "rectangular":
            h = 0.5 * self.pitch
            v = jnp.stack(
                [jnp.stack([h, h]), jnp.stack([-h, h]), jnp.stack([-h, -h]), jnp.stack([h, -h])]
            )
        else:
            r = self.pitch / jnp.sqrt(3.0)
            ang = jnp.deg2rad(30.0 + 60.0 * jnp.arange(6))
            v = r * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)
        return self.to_array_frame(v)

    def sample_cell(self, uv: Float[ArrayLike, "... 3"]) -> Float[ArrayLike, "... 2"]:
        """Vector form of ``sample_cell_xy``."""
        return jnp.stack(self.sample_cell_xy(uv[..., 0], uv[..., 1], uv[..., 2]), axis=-1)

    def cell_area(self) -> Float[ArrayLike, ""]:
        """Area of one cell, mm²."""
        return self.pitch * self.row_spacing
