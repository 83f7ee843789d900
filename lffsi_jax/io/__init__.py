"""File formats at the edges (the only side effects): every write is atomic (temporary name, then
rename) and every read error names the file.

Cameras: ``load_camera(path) -> optics.Camera`` and ``save_camera(camera, path)`` (``camera.toml``).
Images: ``read_tiff(path, bit_depth=None)`` (one 2D image), ``write_tiff(path, image)``.
Stacks (frames × H × W, streamed in pixel blocks, may exceed memory): ``open_stack(path)`` of a
folder of TIFFs, a multi-page TIFF, a ``.npy`` file or a ``.zarr`` array, and ``write_stack``.
Particle frames for the flow: ``open_particle_frames(path)`` (raw frames or view files).
Point clouds: ``write_points_csv`` / ``read_points_csv`` (``x_mm,y_mm,z_mm,residual,confidence``),
``write_points_vtp``, ``write_surface``, ``write_height_vtp``.
Fields: ``write_netcdf(path, dataset)``, ``write_vti(path, x, y, z, point_data)``,
``write_flow(out, dataset)`` (``flow.nc`` + one ``.vti`` per pair).
Tracks: ``write_tracks(out, tracks, bins)`` (``tracks.nc`` + ``tracks.vtp``), ``read_tracks``.

Names load on first use (each from its own module).
"""

from importlib import import_module

_WHERE = {
    "load_camera": "camera_file",
    "save_camera": "camera_file",
    "camera_from_dict": "camera_file",
    "camera_to_dict": "camera_file",
    "read_tiff": "tiff",
    "write_tiff": "tiff",
    "Stack": "stacks",
    "open_stack": "stacks",
    "write_stack": "stacks",
    "StackWriter": "stacks",
    "ViewFrames": "frames",
    "open_particle_frames": "frames",
    "read_points_csv": "pointcloud",
    "write_points_csv": "pointcloud",
    "write_points_vtp": "pointcloud",
    "write_surface": "pointcloud",
    "write_height_vtp": "pointcloud",
    "write_netcdf": "fields",
    "write_vti": "fields",
    "write_flow": "fields",
    "tracks_dataset": "tracks",
    "read_tracks": "tracks",
    "write_tracks": "tracks",
    "write_tracks_vtp": "tracks",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(f"lffsi_jax.io.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'lffsi_jax.io' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
