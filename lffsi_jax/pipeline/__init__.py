"""``lffsi run``: validated config → synthesise-if-needed → calibrate → POD → per-frame surface
and MART tasks, per-pair 3D PIV tasks (in this process or on Dask workers) → recomposition →
NetCDF, Zarr, VTK, report and figures; resumable."""

from lffsi_jax.pipeline._calibration import calibrate_files
from lffsi_jax.pipeline._config import RunConfig, builtin_config, load_run_config
from lffsi_jax.pipeline._inputs import check_inputs, describe_run
from lffsi_jax.pipeline._outputs import write_vtk
from lffsi_jax.pipeline._report import summary_lines
from lffsi_jax.pipeline._run import run_pipeline

__all__ = [
    "RunConfig",
    "builtin_config",
    "calibrate_files",
    "check_inputs",
    "describe_run",
    "load_run_config",
    "run_pipeline",
    "summary_lines",
    "write_vtk",
]
