"""The unfocused (1.0) plenoptic camera as a frozen pytree.

Geometry (all lengths in mm): object → optional flat refracting layers (e.g. water,
window, air gap) → thin main lens (focal length F) → microlens array at the image
distance s_i = F(1 − M) → sensor at ``sensor_gap`` (default: the microlens focal
length f) behind the array, optionally seen through a relay of magnification
``relay``. World frame: z along the optical axis, z = 0 on the nominal focal plane,
+z away from the camera; world slopes are dx/dz in the object medium.

Optional imperfections (off by default, at no cost): radial distortion of the main lens in
the microlens-array plane, natural (cos⁴) vignetting, and per-lenslet jitter and
transmission (``Lattice``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from lffsi_jax.optics import _rtm as rtm
from lffsi_jax.optics._lattice import Lattice, along_last

_UNDISTORT_STEPS = 6  # Newton steps of the inverse distortion (quadratic: 1e-2 → 1e-32 in 4)


class Camera(eqx.Module):
    """A plenoptic camera.

    Attributes (arrays are differentiable, ints/strings static):
        main_focal: main-lens focal length F, mm.
        magnification: lateral magnification M at the focal plane (negative: inverted image).
        aperture: main-lens aperture diameter D, mm.
        lattice: the microlens array (pitch, rotation, offset in the MLA plane).
        mla_focal: microlens focal length f, mm.
        sensor_gap: distance microlens array → sensor (or relayed image plane), mm.
        pixel_pitch: sensor pixel pitch, mm.
        width_px, height_px: sensor size in pixels (static).
        bit_depth: bits per pixel of the raw frames (static).
        sensor_offset: centre of the sensor relative to the optical axis, mm (sensor plane).
        relay: magnification from the microlens focal plane to the sensor (1 = no relay).
        layers: thickness (mm) and refractive index of flat layers, lens outwards, shape (k, 2).
        gap: air distance from the main lens to the first layer, mm.
        n_object: refractive index of the object medium.
        stop_distance, stop_diameter: an optional second circular stop behind the lens
            (mechanical vignetting), mm; ``inf`` diameter disables it.
        distortion: optional radial distortion (k1 in mm⁻², k2 in mm⁻⁴) of the main lens in the
            microlens-array plane: a ray meets the array at m·(1 + k1·|m|² + k2·|m|⁴) instead of
            m (mm from the optical axis), from the same aperture point. ``None`` = none.
        natural_vignetting: weight every ray by cos⁴θ of its angle behind the main lens
            (static; the renderers honour it).
    """

    main_focal: Float[ArrayLike, ""]
    magnification: Float[ArrayLike, ""]
    aperture: Float[ArrayLike, ""]
    lattice: Lattice
    mla_focal: Float[ArrayLike, ""]
    sensor_gap: Float[ArrayLike, ""]
    pixel_pitch: Float[ArrayLike, ""]
    sensor_offset: Float[ArrayLike, "2"]
    relay: Float[ArrayLike, ""]
    layers: Float[ArrayLike, "k 2"]
    gap: Float[ArrayLike, ""]
    n_object: Float[ArrayLike, ""]
    stop_distance: Float[ArrayLike, ""]
    stop_diameter: Float[ArrayLike, ""]
    width_px: int = eqx.field(static=True)
    height_px: int = eqx.field(static=True)
    bit_depth: int = eqx.field(static=True, default=12)
    distortion: Float[ArrayLike, "2"] | None = None
    natural_vignetting: bool = eqx.field(static=True, default=False)

    def __init__(
        self,
        main_focal,
        magnification,
        lattice: Lattice,
        mla_focal,
        pixel_pitch,
        width_px: int,
        height_px: int,
        *,
        f_number=None,
        sensor_gap=None,
        bit_depth: int = 12,
        sensor_offset=(0.0, 0.0),
        relay=1.0,
        layers=(),
        gap=0.0,
        n_object=1.0,
        stop_distance=0.0,
        stop_diameter=math.inf,
        distortion=None,
        natural_vignetting: bool = False,
    ):
        as_f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
        self.main_focal = as_f(main_focal)
        self.magnification = as_f(magnification)
        self.lattice = lattice
        self.mla_focal = as_f(mla_focal)
        self.sensor_gap = self.mla_focal if sensor_gap is None else as_f(sensor_gap)
        self.pixel_pitch = as_f(pixel_pitch)
        self.width_px, self.height_px, self.bit_depth = (
            int(width_px),
            int(height_px),
            int(bit_depth),
        )
        self.sensor_offset = as_f(sensor_offset).reshape(2)
        self.relay = as_f(relay)
        self.layers = as_f(layers).reshape(-1, 2)
        self.gap = as_f(gap)
        self.n_object = as_f(n_object)
        self.stop_distance = as_f(stop_distance)
        self.stop_diameter = as_f(stop_diameter)
        self.distortion = None if distortion is None else as_f(distortion).reshape(2)
        self.natural_vignetting = bool(natural_vignetting)
        s_i = self.main_focal * (1.0 - self.magnification)
        if f_number is None:  # image-side f-number matched to the microlenses: s_i/D = f/p
            self.aperture = s_i * self.lattice.pitch / self.mla_focal
        else:
            self.aperture = self.main_focal / as_f(f_number)

    def replace(self, **changes) -> Camera:
        """The same camera with some constructor arguments changed (e.g. ``pixel_pitch``,
        ``width_px``, ``lattice``, ``distortion``); the aperture is kept through its f-number."""
        args = dict(
            main_focal=self.main_focal,
            magnification=self.magnification,
            lattice=self.lattice,
            mla_focal=self.mla_focal,
            pixel_pitch=self.pixel_pitch,
            width_px=self.width_px,
            height_px=self.height_px,
            f_number=self.f_number,
            sensor_gap=self.sensor_gap,
            bit_depth=self.bit_depth,
            sensor_offset=self.sensor_offset,
            relay=self.relay,
            layers=self.layers,
            gap=self.gap,
            n_object=self.n_object,
            stop_distance=self.stop_distance,
            stop_diameter=self.stop_diameter,
            distortion=self.distortion,
            natural_vignetting=self.natural_vignetting,
        )
        unknown = set(changes) - set(args)
        if unknown:
            raise ValueError(
                f"Camera.replace: unknown argument(s) {sorted(unknown)}; use {sorted(args)}"
            )
        args.update(changes)
        return Camera(**args)

    # ---- main-lens distortion in the microlens-array plane ------------------------------
    def distort_xy(self, x, y):
        """Undistorted → distorted array-plane position (mm), radial about the optical axis."""
        if self.distortion is None:
            return x, y
        r2 = x * x + y * y
        f = 1.0 + self.distortion[0] * r2 + self.distortion[1] * r2 * r2
        return x * f, y * f

    def undistort_xy(self, x, y):
        """Inverse of ``distort_xy``: Newton on the radius ratio q = r_u/r_d (fixed steps,
        differentiable; valid while r(1 + k1 r² + k2 r⁴) increases with r)."""
        if self.distortion is None:
            return x, y
        k1, k2 = self.distortion[0], self.distortion[1]
        a, b = k1 * (x * x + y * y), k2 * (x * x + y * y) ** 2

        def step(_, q):
            q2 = q * q
            g = q * (1.0 + a * q2 + b * q2 * q2) - 1.0
            return q - g / (1.0 + 3.0 * a * q2 + 5.0 * b * q2 * q2)

        q = jax.lax.fori_loop(0, _UNDISTORT_STEPS, step, 1.0 / (1.0 + a + b))
        return x * q, y * q

    # ---- first-order quantities -------------------------------------------------------
    @property
    def image_distance(self) -> Float[ArrayLike, ""]:
        """Main lens → microlens array, s_i = F(1 − M), mm."""
        return self.main_focal * (1.0 - self.magnification)

    @property
    def object_distance(self) -> Float[ArrayLike, ""]:
        """Air-equivalent (reduced) distance lens → focal plane, s_o = F(1 − 1/M), mm."""
        return self.main_focal * (1.0 - 1.0 / self.magnification)

    @property
    def f_number(self) -> Float[ArrayLike, ""]:
        """Main-lens f-number F/D."""
        return self.main_focal / self.aperture

    @property
    def object_pitch(self) -> Float[ArrayLike, ""]:
        """One microlens in object space at the focal plane, pitch/|M| in mm (depth-error unit)."""
        return self.lattice.pitch / jnp.abs(self.magnification)

    @property
    def object_medium_distance(self) -> Float[ArrayLike, ""]:
        """Physical distance from the last flat interface to the focal plane, mm."""
        reduced = self.gap + jnp.sum(self.layers[:, 0] / self.layers[:, 1])
        return self.n_object * (self.object_distance - reduced)

    @property
    def microimage_scale(self) -> Float[ArrayLike, ""]:
        """Microimage centre / microlens centre ratio, (s_i + gap)/s_i."""
        return (self.image_distance + self.sensor_gap) / self.image_distance

    def object_to_lens(self, z: ArrayLike) -> Float[ArrayLike, "2 2"]:
        """Ray-transfer matrix from depth ``z`` (object medium) to just before the main lens."""
        mats = [rtm.free_space(self.object_medium_distance + z)]
        n_prev = self.n_object
        for k in range(self.layers.shape[0] - 1, -1, -1):
            t, n = self.layers[k, 0], self.layers[k, 1]
            mats += [rtm.flat_interface(n_prev, n), rtm.free_space(t)]
            n_prev = n
        mats += [rtm.flat_interface(n_prev, 1.0), rtm.free_space(self.gap)]
        return rtm.compose(*mats)

    def reduced_depth(self, z: ArrayLike) -> Float[ArrayLike, "..."]:
        """Air-equivalent object distance of world depth ``z``: s_o + z/n_object, mm."""
        return self.object_distance + jnp.asarray(z) / self.n_object

    # ---- sensor coordinates ------------------------------------------------------------
    def sensor_to_pixel_xy(self, x, y):
        """Component form of ``sensor_to_pixel``: (column, row)."""
        return (
            (self.relay * x - self.sensor_offset[0]) / self.pixel_pitch + (self.width_px - 1) / 2,
            (self.relay * y - self.sensor_offset[1]) / self.pixel_pitch + (self.height_px - 1) / 2,
        )

    def pixel_to_sensor_xy(self, col, row):
        """Component form of ``pixel_to_sensor``: (x, y) mm."""
        return (
            ((col - (self.width_px - 1) / 2) * self.pixel_pitch + self.sensor_offset[0])
            / self.relay,
            ((row - (self.height_px - 1) / 2) * self.pixel_pitch + self.sensor_offset[1])
            / self.relay,
        )

    def sensor_to_pixel(self, xy: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "... 2"]:
        """Microlens-focal-plane position (mm) → sensor pixel coordinates (column, row)."""
        centre = jnp.array(
            [(self.width_px - 1) / 2, (self.height_px - 1) / 2], dtype=self.pixel_pitch.dtype
        )
        return (
            self.relay * xy - along_last(self.sensor_offset, xy)
        ) / self.pixel_pitch + along_last(centre, xy)

    def pixel_to_sensor(self, px: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "... 2"]:
        """Sensor pixel coordinates (column, row) → microlens-focal-plane position, mm."""
        centre = jnp.array(
            [(self.width_px - 1) / 2, (self.height_px - 1) / 2], dtype=self.pixel_pitch.dtype
        )
        return (
            (px - along_last(centre, px)) * self.pixel_pitch + along_last(self.sensor_offset, px)
        ) / self.relay

    def microimage_centers(self) -> Float[ArrayLike, "n_t n_s 2"]:
        """Microimage centres in pixel coordinates (column, row): lenslet centres ×
        (s_i + gap)/s_i."""
        return self.sensor_to_pixel(self.lattice.centers() * self.microimage_scale)

    @property
    def pixels_per_lenslet(self) -> Float[ArrayLike, ""]:
        """Microimage pitch in sensor pixels."""
        return self.lattice.pitch * self.microimage_scale * self.relay / self.pixel_pitch

    # ---- perspectives and depth --------------------------------------------------------
    def baseline(self, uv: ArrayLike) -> Float[ArrayLike, "... 2"]:
        """Aperture displacement B = −s_i·h/f (mm) of perspective ``uv`` (pixels from the
        microimage centre)."""
        h = jnp.asarray(uv) * self.pixel_pitch / self.relay
        return -self.image_distance * h / self.sensor_gap

    def disparity(self, z: ArrayLike, uv: ArrayLike) -> Float[ArrayLike, "... 2"]:
        """Disparity of a point at depth ``z`` (mm) in view ``uv`` relative to the centre view.

        d = B(1 − s_i/S_i') from the thin-lens relation (paper Eq. 2), in microlens units.
        """
        s_img = 1.0 / (1.0 / self.main_focal - 1.0 / self.reduced_depth(z))
        factor = 1.0 - self.image_distance / s_img
        return self.baseline(uv) * factor[..., None] / self.lattice.pitch

    def depth_from_disparity(self, d: ArrayLike, baseline: ArrayLike) -> Float[ArrayLike, "..."]:
        """Invert Eq. 2: depth z (mm) from disparity ``d`` (microlens units) at aperture
        displacement ``baseline`` (mm)."""
        ratio = jnp.asarray(d) * self.lattice.pitch / jnp.asarray(baseline)
        inv_so = 1.0 / self.main_focal - (1.0 - ratio) / self.image_distance
        return (1.0 / inv_so - self.object_distance) * self.n_object
