"""Calibration from files, the one road for ``lffsi calibrate`` and ``lffsi run``: read the
images, ``calib.calibrate``, write the calibration file and its ``CAL.report/`` folder (the
report also when calibration fails)."""

from __future__ import annotations

from pathlib import Path


def calibrate_files(
    camera: Path,
    target: Path,
    white: Path,
    out: Path,
    *,
    dark: Path | None = None,
    order: int | str = "auto",
    z_order: int | None = None,
    uv_radius: float | None = None,
    view_kernel: str = "bilinear",
    centres: str = "auto",
):
    """Fit the lenslet grid and the DLFC from the files ``camera`` (camera.toml), ``target``
    (target TOML), ``white`` and ``dark`` (TIFF); write ``out`` (.npz, atomically) and
    ``report_folder(out)``. Returns the ``calib.CalibrationResult``. ``view_kernel``,
    ``centres``: as ``calib.calibrate``.

    Raises ``calib.CalibrationError`` naming the report folder when the fit fails.
    """
    from lffsi_jax.calib import (
        CalibrationError,
        calibrate,
        load_target,
        provenance_inputs,
        save_calibration,
    )
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.io.tiff import read_tiff
    from lffsi_jax.viz import calibration_report, report_folder

    tgt, white_img = load_target(target), read_tiff(white)
    folder = report_folder(out)
    try:
        result = calibrate(
            white_img,
            [read_tiff(f) for f in tgt.files],
            tgt,
            load_camera(camera),
            dark=None if dark is None else read_tiff(dark),
            order=order,
            z_order=z_order,
            uv_radius=uv_radius,
            name=str(white),
            view_kernel=view_kernel,
            centres=centres,
        )
    except CalibrationError as err:
        if err.result is None:
            raise
        calibration_report(err.result, white_img, folder)
        raise CalibrationError(f"{err} (report: {folder}/)") from None
    save_calibration(
        out,
        grid=result.grid,
        dlfc=result.dlfc,
        report=result.report,
        camera_toml=Path(camera).read_text(),
        inputs=provenance_inputs(white, tgt, camera, dark),
        view_kernel=result.view_kernel,
        aperture_radius_px=result.aperture_radius_px,
        view_positions=dict(result.view_positions),
    )
    calibration_report(result, white_img, folder)
    return result
