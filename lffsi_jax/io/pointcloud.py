"""Point clouds and fitted surfaces on disk (``lffsi surface``), all written atomically.

* ``points.csv``: header exactly ``x_mm,y_mm,z_mm,residual,confidence``; one row per *valid*
  point (flagged points are never written); residual in lenslets (microlens units),
  confidence in [0, 1].
* ``points.vtp``: the same points as VTK PolyData (vertices) with ``residual`` and
  ``confidence`` point data, for ParaView.
* ``surface.vts``: the fitted height grid as a VTK structured grid (z = height) with point data
  ``height_mm``, ``k_max_per_mm``, ``k1_per_mm``, ``k2_per_mm``, ``support``; ``surface.npz``:
  the same arrays (``x_mm``, ``y_mm``, ``z_mm``, …).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.io._atomic import atomic_write

HEADER = "x_mm,y_mm,z_mm,residual,confidence"


def _atomic(path: Path, write, suffix: str) -> Path:
    return atomic_write(path, write, suffix=suffix)


def _valid_rows(xyz, residual, confidence, valid):
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    residual = np.asarray(residual, np.float64).reshape(-1)
    confidence = np.asarray(confidence, np.float64).reshape(-1)
    if not residual.shape[0] == confidence.shape[0] == xyz.shape[0]:
        raise ValueError(
            f"xyz (n, 3), residual (n,), confidence (n,) disagree: {xyz.shape}, "
            f"{residual.shape}, {confidence.shape}"
        )
    keep = np.ones(xyz.shape[0], bool) if valid is None else np.asarray(valid, bool).reshape(-1)
    keep = keep & np.all(np.isfinite(xyz), 1) & np.isfinite(residual) & np.isfinite(confidence)
    return xyz[keep], residual[keep], confidence[keep]


def write_points_csv(path, xyz, residual, confidence, valid=None) -> Path:
    """Write the valid, finite points to ``path`` (CSV, header :data:`HEADER`)."""
    xyz, res, conf = _valid_rows(xyz, residual, confidence, valid)
    body = "".join(
        f"{x:.6f},{y:.6f},{z:.6f},{r:.6g},{c:.6g}\n"
        for (x, y, z), r, c in zip(xyz, res, conf, strict=True)
    )
    text = HEADER + "\n" + body

    def write(tmp):
        Path(tmp).write_text(text)

    return _atomic(Path(path), write, ".csv")


def read_points_csv(path) -> dict[str, np.ndarray]:
    """Read a ``points.csv``: ``xyz`` (n, 3) mm, ``residual`` (n,), ``confidence`` (n,);
    errors name the file (missing, wrong header, bad rows)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    lines = path.read_text().splitlines()
    if not lines or lines[0].strip() != HEADER:
        raise ValueError(
            f"{path}: header must be exactly {HEADER!r}, got {lines[0] if lines else ''!r}"
        )
    rows = [ln for ln in lines[1:] if ln.strip()]
    try:
        data = np.array([[float(v) for v in ln.split(",")] for ln in rows], np.float64).reshape(
            -1, 5
        )
    except ValueError as err:
        raise ValueError(f"{path}: every row needs 5 numbers ({err})") from None
    return {"xyz": data[:, :3], "residual": data[:, 3], "confidence": data[:, 4]}


def write_points_vtp(path, xyz, residual, confidence, valid=None) -> Path:
    """The valid points as VTK PolyData (``.vtp``) with ``residual`` and ``confidence``."""
    import pyvista as pv

    xyz, res, conf = _valid_rows(xyz, residual, confidence, valid)
    cloud = pv.PolyData(xyz) if len(xyz) else pv.PolyData()
    if len(xyz):
        cloud.point_data["residual"] = res
        cloud.point_data["confidence"] = conf
    return _atomic(Path(path), lambda tmp: cloud.save(tmp, binary=True), ".vtp")


def write_surface(path, x, y, z, *, curvature: dict | None = None, support=None) -> Path:
    """Fitted height grid ``z`` (ny, nx) over ``x`` (nx,), ``y`` (ny,) (mm) as ``.vts``
    (structured grid) or ``.npz`` (by the suffix of ``path``), with curvatures (1/mm)."""
    path = Path(path)
    x, y, z = np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64)
    if z.shape != (y.size, x.size):
        raise ValueError(f"z must be (ny, nx) = ({y.size}, {x.size}), got {z.shape}")
    fields = {"height_mm": z}
    for k, v in (curvature or {}).items():
        fields[f"{k}_per_mm"] = np.asarray(v, np.float64)
    if support is not None:
        fields["support"] = np.asarray(support, np.uint8)
    if path.suffix == ".npz":
        arrays = {
            "x_mm": x,
            "y_mm": y,
            "z_mm": z,
            **{k: v for k, v in fields.items() if k != "height_mm"},
        }
        return _atomic(path, lambda tmp: np.savez(tmp, **arrays), ".npz")
    if path.suffix != ".vts":
        raise ValueError(f"{path}: surface file must end in .vts or .npz")
    import pyvista as pv

    gx, gy = np.meshgrid(x, y)
    grid = pv.StructuredGrid(gx[..., None], gy[..., None], z[..., None])
    for k, v in fields.items():
        grid.point_data[k] = np.asarray(v).ravel(order="F")
    return _atomic(path, lambda tmp: grid.save(tmp, binary=True), ".vts")


def write_height_vtp(path, xs, ys, height, point_data: dict[str, NumArray] | None = None) -> Path:
    """A height map z(y, x) (mm, NaN where unknown) on the grid ``xs`` × ``ys`` (mm) as VTK
    PolyData: the finite nodes, triangulated (Delaunay in x, y) when there are at least 3, with
    the same-shaped ``point_data`` arrays sampled at those nodes."""
    import pyvista as pv

    h = np.asarray(height, np.float64)
    gx, gy = np.meshgrid(np.asarray(xs, np.float64), np.asarray(ys, np.float64))
    ok = np.isfinite(h)
    poly = pv.PolyData(np.column_stack([gx[ok], gy[ok], h[ok]]))
    if ok.sum() >= 3:
        poly = poly.delaunay_2d()
    for name, a in (point_data or {}).items():
        poly.point_data[name] = np.asarray(a)[ok]
    return _atomic(Path(path), lambda tmp: poly.save(tmp), ".vtp")
