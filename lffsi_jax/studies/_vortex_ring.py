"""The paper's vortex-ring study (Section 5.2, Fig. 7) on a configurable (reduced) size.

Particles seeded in a box are advected by an analytic :class:`~lffsi_jax.synth.VortexRing`
(wrapped into the box). By default every frame pair gets a fresh seeding (``seeding = 2``:
independent double-frame recordings): a stationary ring in still fluid leaves most particles
almost at rest over a long sequence, and POD cannot tell near-static particles from the
background (the paper assumes particles spatially random over time). An optional speckled
plate oscillates sinusoidally behind them (particles behind it are hidden).
Three cases give the standard deviation of the u, v, w error against the analytic field:

* ``ideal``: 3D PIV of Gaussian-particle volumes at the true positions (correlation error only);
* ``without_structure``: perspective views of the particles → MART → 3D PIV;
* ``with_structure``: views of particles + plate over the whole sequence → POD separation
  (``lffsi_jax.separate``: method of snapshots, automatic mode count) → particle views → MART →
  3D PIV.

Both MART cases use the *same* particle positions and the *same* noise realisation (the noise is
drawn per frame and view from one key), so their difference is the effect of the structure and
its separation alone. The POD of the ``n_frames × (K·n_t·n_s)`` stack is streamed over blocks
of views in two passes (correlation matrix, then the separation of the correlated frames), so
memory is one block of views for all frames; the plate's views are rendered once per distinct
depth. With ``median_background`` each pixel's temporal median is subtracted (from the raw
particle views and from the POD residual alike) before MART: mode 1 holds the mean particle
glow, and removing it alone leaves the separated particles about half as bright.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lffsi_jax.flow import (
    RayProjector,
    VectorField,
    VolumeGrid,
    fit_geometry,
    mart,
    particle_views,
    particle_volume,
    quality,
    surface_views,
    volume_piv,
)
from lffsi_jax.optics import Camera, crop, imperx_b6620
from lffsi_jax.synth import (
    Plate,
    SpeckleTexture,
    VortexRing,
    advect,
    random_particles,
    visible_particles,
    wrap_into,
)


@dataclasses.dataclass
class StudyConfig:
    """Reduced Section 5.2 case (lengths mm, displacements mm/frame)."""

    lenslets: int = 120  # crop of the Table 1 camera (n × n lenslets)
    volume: tuple = (-8.0, 8.0, -8.0, 8.0, -5.0, 5.0)
    voxel: float = 0.15
    views_per_side: int = 9  # 9 × 9 = 81 perspectives, u, v ∈ [−4, 4] px
    density_mm3: float = 0.4  # particles per mm³ (paper: ≈ 0.2 at 0.054 ppm)
    ring_radius: float = 4.0
    ring_core: float = 1.5
    circulation: float = 1.5  # peak swirl ≈ 0.32 Γ/σ ≈ 0.32 mm/frame
    plate_z: tuple = (7.0, 10.0)  # oscillation range behind the volume
    plate_period: int = 40  # frames per plate oscillation (the paper: ≈ 10 cycles in its sequence)
    plate_counts: float = 0.5  # plate radiance scale relative to a particle's peak
    n_frames: int = 400  # frames of the sequence (POD needs many; the paper: > 1000)
    pairs: tuple = (
        100,
        140,
        180,
        220,
        260,
        300,
    )  # first frames of the correlated pairs (independent seedings)
    seeding: int = (
        2  # frames per particle seeding (2: independent double-frame pairs; 0: one seeding)
    )
    median_background: bool = (
        True  # subtract each pixel's temporal median before MART (PIV practice)
    )
    sigma_px: float = 0.7  # particle image blob, lenslets
    noise: float = 0.01  # Gaussian noise, fraction of a particle's peak
    threshold: float = 3.0  # background subtraction before MART, in units of the noise level
    iterations: int = 8
    relaxation: float = 0.8
    views_per_block: int = 9
    windows: tuple = (32, 24, 24)
    overlaps: tuple = (16, 12, 12)
    pod_rule: str | int = "knee"  # rule for separate.select_modes, or a fixed surface-mode count
    pod_views: int = 9  # views per block of the streamed POD passes

    @classmethod
    def small(cls, **overrides) -> StudyConfig:
        """The ``--small`` case of the ring benchmarks: 80² lenslets, 5 × 5 views, a ±5 × 5 × 3
        mm volume and a ring of radius 2.5 mm; ``overrides`` set any other field."""
        kw = dict(
            lenslets=80,
            volume=(-5.0, 5.0, -5.0, 5.0, -3.0, 3.0),
            views_per_side=5,
            views_per_block=5,
            ring_radius=2.5,
            ring_core=1.0,
            circulation=1.0,
            windows=(24, 16),
            overlaps=(12, 8),
        )
        return cls(**(kw | overrides))

    def camera(self) -> Camera:
        return crop(imperx_b6620(), self.lenslets, self.lenslets)

    def uv(self):
        h = (self.views_per_side - 1) // 2
        u = np.arange(-h, h + 1, dtype=np.float32) * (4.0 / max(h, 1))
        return np.stack(np.meshgrid(u, u, indexing="xy"), -1).reshape(-1, 2)

    def plate_depth(self, f) -> np.ndarray:
        """Plate depth of frame(s) ``f``, mm (sinusoid between ``plate_z``)."""
        z0, z1 = self.plate_z
        return z0 + 0.5 * (z1 - z0) * (
            1 - np.cos(2 * np.pi * np.asarray(f, float) / self.plate_period)
        )


def _errors(field: VectorField, ring: VortexRing, object_pitch: float) -> dict:
    true = ring.velocity(field.points())
    err = np.asarray(field.velocity - true)[1:-1, 1:-1, 1:-1].reshape(-1, 3)  # interior vectors
    std = err.std(axis=0)
    return {
        "err_mm": err,
        "std_mm": std,
        "std_microlens": std / object_pitch,
        "rms_mm": np.sqrt((err**2).mean(axis=0)),
        "true_rms_mm": np.sqrt((np.asarray(true) ** 2).mean(axis=(0, 1, 2))),
        "n_vectors": err.shape[0],
        "valid": float(np.mean(np.asarray(field.valid))),
    }


@eqx.filter_jit
def _trajectories(ring, key, n: int, box, n_frames: int, seeding: int):
    """Positions ``(n_frames, n, 3)``: a fresh uniform seeding of ``box`` every ``seeding`` frames
    (0: one seeding for the whole sequence), RK4-advected by one frame per step, wrapped into
    ``box``."""
    m = n_frames if seeding <= 0 else seeding
    n_seeds = -(-n_frames // m)
    p0 = jax.vmap(lambda k: random_particles(k, n, box))(jax.random.split(key, n_seeds))

    def step(p, _):
        q = wrap_into(advect(ring, p), box)
        return q, q

    _, rest = jax.lax.scan(step, p0, None, length=m - 1)
    traj = jnp.concatenate([p0[None], rest]).swapaxes(0, 1).reshape(n_seeds * m, n, 3)
    return traj[:n_frames]


@eqx.filter_jit
def _render(proj, uv, view_ids, view_shape, pos, vis, frames, key, noise, peak, sigma_px):
    """Views ``(n, B, n_t, n_s)`` of particles ``pos`` ``(n, m, 3)`` (intensities ``vis``) in
    frames ``frames`` plus noise, *not* clipped. The noise of (frame f, view k) depends only on
    ``key``, f and k, so every case and pass sees the same realisation."""

    def one(xs):
        p, w, f = xs
        img = particle_views(proj, uv, view_shape, p, w, sigma_px=sigma_px)
        kf = jax.random.fold_in(key, f)
        nz = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(kf, k), view_shape))(view_ids)
        return img + noise * peak * nz

    return jax.lax.map(one, (pos, vis, frames))


@jax.jit
def _background_removed(x, needed, median):
    """``max(x[needed] − median_t(x), 0)`` (``median``) or ``max(x[needed], 0)``; x ``(n, p)``."""
    bg = jnp.where(median, jnp.median(x, axis=0), 0.0)
    return jnp.maximum(x[needed] - bg[None], 0.0)


def run_study(
    cfg: StudyConfig, key, cases=("ideal", "without_structure", "with_structure"), log=print
) -> dict:
    """Run the study; returns ``{case: {"std_mm": (3,), "std_microlens": (3,), ...}}`` (+ ``"pod"``
    diagnostics of the separation when the with-structure case runs)."""
    m = cfg.n_frames if cfg.seeding <= 0 else cfg.seeding
    for p in cfg.pairs:
        if not 0 <= p < cfg.n_frames - 1 or p % m == m - 1:
            raise ValueError(
                f"pair ({p}, {p + 1}) must lie inside the sequence and inside one particle seeding "
                f"(seeding={cfg.seeding} frames): choose pairs p with p % {m} < {m - 1}"
            )
    camera = cfg.camera()
    grid = VolumeGrid.from_bounds(cfg.volume, cfg.voxel)
    uv = cfg.uv()
    vs = (camera.lattice.n_t, camera.lattice.n_s)
    proj = RayProjector(camera)
    geom = fit_geometry(proj, grid, uv, vs)
    ring = VortexRing(
        (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), cfg.ring_radius, cfg.ring_core, cfg.circulation
    )
    box = np.asarray(cfg.volume, float).reshape(3, 2) + np.array([[-1.0, 1.0]] * 3)
    n = round(cfg.density_mm3 * np.prod(box[:, 1] - box[:, 0]))
    kp, kt = jax.random.split(key)
    pos = _trajectories(ring, kp, n, jnp.asarray(box), cfg.n_frames, cfg.seeding).astype(
        jnp.float32
    )
    peak = 1.0 / (2 * np.pi * cfg.sigma_px**2)
    pitch = float(camera.object_pitch)
    needed = sorted({f for p in cfg.pairs for f in (p, p + 1)})
    log(
        f"grid {grid.shape} voxels of {cfg.voxel} mm, {len(uv)} views of {vs}, {n} particles, "
        f"{cfg.n_frames} frames, geometry residual {float(geom.residual):.1e} px"
    )

    def reconstruct(views):
        views = jnp.maximum(
            views - cfg.threshold * cfg.noise * peak, 0.0
        )  # same for both MART cases
        return mart(
            geom,
            views,
            iterations=cfg.iterations,
            relaxation=cfg.relaxation,
            views_per_block=cfg.views_per_block,
        ).volume

    def study_case(views):
        vols = {f: reconstruct(views[i]) for i, f in enumerate(needed)}
        q = float(np.mean([quality(vols[f], particle_volume(grid, pos[f])) for f in needed]))
        res = _merge(
            [
                _errors(
                    volume_piv(vols[f], vols[f + 1], grid, cfg.windows, cfg.overlaps), ring, pitch
                )
                for f in cfg.pairs
            ]
        )
        res["mart_quality"] = q
        return res

    out = {}
    if "ideal" in cases:
        fields = [
            volume_piv(
                particle_volume(grid, pos[f]),
                particle_volume(grid, pos[f + 1]),
                grid,
                cfg.windows,
                cfg.overlaps,
            )
            for f in cfg.pairs
        ]
        out["ideal"] = _merge([_errors(f, ring, pitch) for f in fields])
    with_s = "with_structure" in cases
    if "without_structure" in cases or with_s:
        clean, sep, diag = _sequence_views(cfg, camera, proj, uv, needed, pos, kt, peak, with_s)
        if "without_structure" in cases:
            out["without_structure"] = study_case(clean)
        if with_s:
            thr = cfg.threshold * cfg.noise * peak
            diag["view_quality"] = float(
                np.mean([quality(sep[i], clean[i]) for i in range(len(needed))])
            )
            diag["view_quality_thresholded"] = float(
                np.mean(
                    [
                        quality(jnp.maximum(sep[i] - thr, 0), jnp.maximum(clean[i] - thr, 0))
                        for i in range(len(needed))
                    ]
                )
            )
            diag["intensity_ratio"] = float(jnp.sum(sep) / jnp.sum(clean))
            out["with_structure"] = study_case(sep)
            out["with_structure"]["surface_modes"] = diag["surface_modes"]
            out["pod"] = diag
            log(
                f"POD: {diag['surface_modes']} surface modes of {cfg.n_frames} frames (rule "
                f"{cfg.pod_rule!r}); separated vs structure-free views: Q = "
                f"{diag['view_quality']:.3f} ({diag['view_quality_thresholded']:.3f} after "
                f"background subtraction), intensity ratio {diag['intensity_ratio']:.3f}"
            )
    return out


def _sequence_views(cfg, camera, proj, uv, needed, pos, key, peak, with_structure):
    """Particle views of the ``needed`` frames ``(len(needed), K, n_t, n_s)`` without structure
    and (``with_structure``) after the streamed POD separation of the particle + plate sequence."""
    from lffsi_jax.separate import gram, pod_from_gram, select_modes

    nf, vs = cfg.n_frames, (camera.lattice.n_t, camera.lattice.n_s)
    frames, need = np.arange(nf), jnp.asarray(needed)
    depth = cfg.plate_depth(frames).astype(np.float32)
    uniq, inv = np.unique(np.round(depth, 6), return_inverse=True)
    tex = SpeckleTexture(5 * float(camera.object_pitch), 9 * float(camera.object_pitch), seed=3)
    ones = jnp.ones(pos.shape[:2], jnp.float32)
    vis = (
        jax.vmap(lambda p, z: visible_particles(Plate(z, tex), p))(pos, jnp.asarray(depth))
        if with_structure
        else ones
    )
    hidden = bool(jnp.any(vis < 1))
    blocks = [
        np.arange(i, min(i + cfg.pod_views, len(uv))) for i in range(0, len(uv), cfg.pod_views)
    ]
    med = jnp.asarray(cfg.median_background)

    def raw(ids, w):
        return _render(
            proj,
            jnp.asarray(uv[ids]),
            jnp.asarray(ids),
            vs,
            pos,
            w,
            jnp.asarray(frames),
            key,
            cfg.noise,
            peak,
            cfg.sigma_px,
        )

    def plate_frames(ids, r=None):
        surf = jnp.stack(
            [cfg.plate_counts * peak * surface_views(camera, Plate(z, tex), uv[ids]) for z in uniq]
        )
        r = raw(ids, vis) if r is None or hidden else r
        return jnp.maximum(r + surf[jnp.asarray(inv)], 0.0).reshape(nf, -1)

    diag, uk = {}, None
    if with_structure:
        c = np.zeros((nf, nf))
        for ids in blocks:  # pass 1: C = X Xᵀ over blocks of views
            c += gram(plate_frames(ids))
        pod = pod_from_gram(c, len(uv) * vs[0] * vs[1])
        k = cfg.pod_rule if isinstance(cfg.pod_rule, int) else select_modes(pod, cfg.pod_rule)
        uk = pod.temporal[:, :k]
        sig = np.asarray(pod.sigma)
        diag = {
            "surface_modes": int(k),
            "sigma_head": (sig[:12] / sig[0]).tolist(),
            "distinct_depths": len(uniq),
        }
    clean, sep = [], []
    for ids in (
        blocks
    ):  # pass 2: structure-free views; particles = max(X − U_k U_kᵀ X, 0) as separate.split_block
        r = raw(ids, ones)
        clean.append(
            _background_removed(jnp.maximum(r, 0.0).reshape(nf, -1), need, med).reshape(
                len(needed), len(ids), *vs
            )
        )
        if with_structure:
            x = plate_frames(ids, r)
            sep.append(
                _background_removed(x - uk @ (uk.T @ x), need, med).reshape(
                    len(needed), len(ids), *vs
                )
            )
    clean = jnp.concatenate(clean, axis=1)
    return clean, (jnp.concatenate(sep, axis=1) if with_structure else None), diag


def _merge(errs: list[dict]) -> dict:
    """Average the per-pair statistics (std combined in quadrature)."""
    out = {
        key: np.sqrt(np.mean([e[key] ** 2 for e in errs], axis=0))
        for key in ("std_mm", "std_microlens", "rms_mm", "true_rms_mm")
    }
    out["err_mm"] = np.concatenate(
        [e["err_mm"] for e in errs]
    )  # (n_vectors, 3) interior errors, all pairs
    out["n_vectors"] = int(sum(e["n_vectors"] for e in errs))
    out["valid"] = float(np.mean([e["valid"] for e in errs]))
    return out
