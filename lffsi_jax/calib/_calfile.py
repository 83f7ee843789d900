"""The calibration file (``lffsi calibrate --out CAL``): one ``.npz`` archive.

Keys: ``format``; ``grid/...`` (the lenslet grid, ``lightfield.grid_to_arrays``, so
``lightfield.load_grid(CAL)`` reads it too); ``dlfc/coeffs`` (n_terms, 2), ``dlfc/exponents``
(n_terms, 5), ``dlfc/center``, ``dlfc/half_range`` (5,), ``dlfc/order``, ``dlfc/z_order`` (0 in
files written before it existed); ``report/depths`` (mm), ``report/rms_per_depth``,
``report/points_per_depth``, ``report/views`` (px),
``report/rms_per_view`` (lenslets), ``report/rms``, ``report/condition_number``;
``views/kernel`` (the view-sampling kernel the target views were decoded with,
``lightfield.KERNELS``; "bilinear" in files written before it existed),
``views/aperture_radius_px`` (radius of the lit microimage disk in the white image, px; absent
in older files), ``views/uv/KERNEL`` (report/views' shape: where the views decoded with that
other kernel look from in the DLFC's (u, v), px, NaN where not measured; absent in older
files: the surface stage then models it), ``views/window`` (the Gaussian kernel's tap window,
``lightfield.GAUSSIAN_WINDOW``; absent in files written with the earlier one-sided window, whose
measured Gaussian positions no longer describe the kernel and are dropped on loading);
``camera_toml`` (text); ``provenance/software``,
``provenance/created`` (ISO 8601 UTC), ``provenance/inputs`` (JSON: file name → SHA-256).
Written atomically; no pickles.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.calib._dlfc import DLFC, FitReport, exponents
from lffsi_jax.calib._pipeline import view_rows
from lffsi_jax.io._atomic import atomic_write

FORMAT = "lffsi_jax.calibration/1"


class Calibration(NamedTuple):
    """A loaded calibration: grid (``LensletGrid``), DLFC model, fit summary, camera TOML text,
    provenance, the kernel its target views were sampled with (``lightfield.KERNELS``), the
    radius of the lit microimage disk (px; None: not measured, files before it existed) and
    ``view_positions``: kernel → (k, 2) where that kernel's views of ``report["views"]`` look
    from in the DLFC's (u, v), px (NaN: not measured; None or missing kernel: not measured)."""

    grid: object
    dlfc: DLFC
    report: dict
    camera_toml: str
    provenance: dict
    view_kernel: str = "bilinear"
    aperture_radius_px: float | None = None
    view_positions: dict | None = None

    @property
    def uv_radius(self) -> float | None:
        """Largest |(u, v)| of the calibration's own perspectives (``report["views"]``), px; None
        where the report lists none."""
        views = np.asarray(self.report.get("views", np.zeros((0, 2))))
        return float(np.max(np.hypot(views[:, 0], views[:, 1]))) if views.size else None

    def measured_uv(self, kernel: str, uv: NumArray) -> np.ndarray | None:
        """(n, 2) float32 px: where ``kernel``'s views ``uv`` (n, 2) px look from, as measured
        (:attr:`view_positions`, in the order of ``uv``); None unless every one was measured."""
        pos = (self.view_positions or {}).get(kernel)
        views = np.asarray(self.report.get("views", np.zeros((0, 2))))
        if pos is None or views.shape != np.shape(pos):
            return None
        idx, found = view_rows(uv, views)
        got = np.asarray(pos)[idx]
        return got.astype(np.float32) if found.all() and np.isfinite(got).all() else None


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_calibration(
    path: str | Path,
    *,
    grid,
    dlfc: DLFC,
    report: FitReport,
    camera_toml: str,
    inputs: dict[str, str | Path],
    view_kernel: str = "bilinear",
    aperture_radius_px: FloatLike | None = None,
    view_positions: dict | None = None,
) -> Path:
    """Write the calibration file atomically; ``inputs`` maps a role/name to a file to checksum;
    ``view_kernel``: how the target views were sampled; ``aperture_radius_px``: the lit
    microimage disk's radius (``lightfield.aperture_radius``); ``view_positions``: kernel →
    (k, 2) measured view positions (``CalibrationResult.view_positions``)."""
    from lffsi_jax._version import __version__
    from lffsi_jax.lightfield import GAUSSIAN_WINDOW, grid_to_arrays

    arrays = {
        "format": np.array(FORMAT),
        **grid_to_arrays(grid),
        "dlfc/coeffs": np.asarray(dlfc.coeffs, np.float64),
        "dlfc/exponents": dlfc.exponents,
        "dlfc/center": np.asarray(dlfc.center, np.float64),
        "dlfc/half_range": np.asarray(dlfc.half_range, np.float64),
        "dlfc/order": np.array(dlfc.order),
        "dlfc/z_order": np.array(dlfc.z_order),
        **report_arrays(report),
        "views/kernel": np.array(view_kernel),
        "views/window": np.array(GAUSSIAN_WINDOW),
        **(
            {}
            if aperture_radius_px is None
            else {"views/aperture_radius_px": np.array(float(aperture_radius_px))}
        ),
        **{
            f"views/uv/{k}": np.asarray(v, np.float64)
            for k, v in dict(view_positions or {}).items()
        },
        "camera_toml": np.array(camera_toml),
        "provenance/software": np.array(f"lffsi_jax {__version__}"),
        "provenance/created": np.array(
            datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        ),
        "provenance/inputs": np.array(
            json.dumps({k: {"path": str(v), "sha256": sha256(v)} for k, v in inputs.items()})
        ),
    }
    return atomic_write(path, lambda tmp: np.savez(tmp, **arrays), suffix=".npz")


def report_arrays(report: FitReport) -> dict[str, np.ndarray]:
    """The ``report/…`` keys of a calibration file for a fit report."""
    return {
        "report/depths": np.asarray(report.depths),
        "report/rms_per_depth": np.asarray(report.rms_per_depth),
        "report/points_per_depth": np.asarray(report.points_per_depth),
        "report/views": np.asarray(report.views),
        "report/rms_per_view": np.asarray(report.rms_per_view),
        "report/rms": np.array(report.rms),
        "report/condition_number": np.array(report.condition_number),
    }


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration file; errors name the file and the missing/bad key."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with open(path, "rb") as fh:  # our own handle: NumPy leaks its own on a corrupt archive
        try:
            z = np.load(fh, allow_pickle=False)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise ValueError(
                f"{path}: not a calibration file ({err}); give the .npz "
                "written by `lffsi calibrate`"
            ) from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError(
                f"{path}: not a calibration file (a single array, not an .npz archive)"
            )
        try:
            return _read(z, path)
        except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as err:
            raise ValueError(
                f"{path}: damaged calibration file ({err}); rerun `lffsi calibrate`"
            ) from None


def _read(z, path: Path) -> Calibration:
    """The calibration held by an open archive ``z`` (checks name ``path`` and the key)."""
    from lffsi_jax.lightfield import GAUSSIAN_WINDOW, KERNELS, grid_from_arrays

    with z:
        if "format" not in z or str(z["format"]) != FORMAT:
            raise ValueError(f"{path}: not a calibration file (format key missing or not {FORMAT})")
        need = [
            "dlfc/coeffs",
            "dlfc/exponents",
            "dlfc/center",
            "dlfc/half_range",
            "dlfc/order",
            "camera_toml",
        ]
        missing = [k for k in need if k not in z]
        if missing:
            raise ValueError(f"{path}: missing key(s) {', '.join(missing)}")
        order = int(z["dlfc/order"])
        z_order = int(z["dlfc/z_order"]) if "dlfc/z_order" in z else 0  # files before z_order: none
        coeffs = z["dlfc/coeffs"]
        exps = exponents(order, z_order)
        if not np.array_equal(z["dlfc/exponents"], exps) or coeffs.shape != (exps.shape[0], 2):
            raise ValueError(
                f"{path}: dlfc/exponents or dlfc/coeffs do not match dlfc/order = {order}, "
                f"dlfc/z_order = {z_order}"
            )
        if not (np.all(np.isfinite(coeffs)) and np.all(z["dlfc/half_range"] > 0)):
            raise ValueError(f"{path}: dlfc/coeffs not finite or dlfc/half_range not positive")
        dlfc = DLFC(
            jnp.asarray(coeffs),
            jnp.asarray(z["dlfc/center"]),
            jnp.asarray(z["dlfc/half_range"]),
            order,
            z_order,
        )
        grid = grid_from_arrays(z, source=str(path))
        report = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("report/")}
        prov = {k.split("/", 1)[1]: str(z[k]) for k in z.files if k.startswith("provenance/")}
        if "inputs" in prov:
            prov["inputs"] = json.loads(prov["inputs"])
        kernel = (
            str(z["views/kernel"]) if "views/kernel" in z else "bilinear"
        )  # older files: bilinear
        if kernel not in KERNELS:
            raise ValueError(f"{path}: views/kernel = {kernel!r} is not one of {tuple(KERNELS)}")
        radius = float(z["views/aperture_radius_px"]) if "views/aperture_radius_px" in z else None
        if radius is not None and not radius > 0:
            raise ValueError(
                f"{path}: views/aperture_radius_px = {radius} is not a positive radius"
            )
        positions = {}
        for k in (f for f in z.files if f.startswith("views/uv/")):
            name, pos = k.split("/", 2)[2], z[k]
            if name not in KERNELS or pos.shape != np.shape(report.get("views", ())):
                raise ValueError(
                    f"{path}: {k} must be a kernel of {tuple(KERNELS)} with one (u, v) per "
                    f"report/views row, got shape {pos.shape}; rerun `lffsi calibrate`"
                )
            positions[name] = pos
        window = str(z["views/window"]) if "views/window" in z else "one-sided"
        if window != GAUSSIAN_WINDOW:  # written for the earlier Gaussian window
            positions.pop("gaussian", None)  # the surface stage models them instead
            if kernel == "gaussian":
                warnings.warn(
                    f"{path}: its target views were decoded with the earlier one-sided Gaussian "
                    f"window (views/window = {window!r}); the views `lffsi surface` decodes now "
                    "look from slightly further out. Rerun `lffsi calibrate` for this camera",
                    stacklevel=2,
                )
        return Calibration(
            grid, dlfc, report, str(z["camera_toml"]), prov, kernel, radius, positions
        )
