"""Robust separation (``separate_stack``, ``algorithm="robust"``): an independent NumPy reference,
block-size invariance, quality against plain POD and the noise floor, settings validation, CLI."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import tifffile
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from lffsi_jax.cli.main import main
from lffsi_jax.io.stacks import write_stack
from lffsi_jax.separate import SeparateSettings, q_star, separate_stack, ssim


def depth_scene(n=40, h=48, w=64, seed=0, density=0.004, static=0.15, noise=0.01):
    """A speckle plate moving in depth (its image shifts by ±3 px and its blur σ goes 0.5 → 1.3 px
    with a sinusoidal depth, 10-frame period), sparse Gaussian particles (σ 0.7 px, amplitude
    0.4–0.8, 15 % static: a temporal mean ≈ 15 % of their RMS), read noise σ ``noise`` plus
    shot-like noise 0.01·√signal. Returns float32 (frames, true particles, true surface)."""
    rng = np.random.default_rng(seed)
    tex = ndimage.gaussian_filter(rng.random((h + 16, w + 16)), 2.0)
    tex = (tex - tex.min()) / np.ptp(tex)
    z = np.sin(2 * np.pi * np.arange(n) / 10)
    surf = np.stack(
        [
            0.5
            * ndimage.gaussian_filter(
                ndimage.shift(tex, (0, 3 * zi), order=3), 0.5 + 0.4 * (1 + zi)
            )[8:-8, 8:-8]
            for zi in z
        ]
    )
    m = int(density * h * w)
    pos, vel = rng.random((m, 2)) * (h, w), rng.normal(0, 1.5, (m, 2))
    vel[: int(static * m)] = 0
    amp = rng.uniform(0.4, 0.8, m)
    yy, xx = np.mgrid[:h, :w]
    part = np.zeros((n, h, w))
    for t in range(n):
        for (py, px), a in zip((pos + t * vel) % (h, w), amp, strict=True):
            part[t] += a * np.exp(-((yy - py) ** 2 + (xx - px) ** 2) / (2 * 0.7**2))
    clean = surf + part
    x = (
        clean
        + noise * rng.standard_normal(clean.shape)
        + 0.01 * np.sqrt(clean) * rng.standard_normal(clean.shape)
    )
    return x.astype(np.float32), part.astype(np.float32), surf.astype(np.float32)


X, PART, SURF = depth_scene()


def reference(x, k, iterations, threshold):
    """The robust algorithm in float64 NumPy on the whole matrix (dense eigh of each Gram)."""
    x = x.reshape(x.shape[0], -1).astype(np.float64)

    def top(y):
        u = np.linalg.eigh(y @ y.T)[1]
        return u[:, ::-1][:, :k]

    y = x
    for _ in range(iterations + 1):
        u = top(y)
        low = u @ (u.T @ y)
        r = x - low
        med = np.median(r, axis=0)
        y = x - np.maximum(r - med, 0)
    d = r - med
    sigma = 1.4826 * np.median(np.abs(d), axis=0)
    return low + med, np.maximum(d - threshold * sigma, 0)


@settings(max_examples=6, deadline=None)
@given(
    block=st.sampled_from([7, 250, 1000, None]),
    iterations=st.sampled_from([0, 2]),
    threshold=st.floats(0.0, 2.0),
)
def test_streamed_equals_dense_reference(block, iterations, threshold):
    """Any pixel block size gives the dense float64 reference (float32 rounding: 1e-4 of the
    surface range)."""
    x = X[:24, :20, :30]
    s_ref, p_ref = reference(x, 3, iterations, threshold)
    cfg = SeparateSettings(
        modes=3,
        iterations=iterations,
        threshold=threshold,
        method="snapshots",
        block_size=block,
        out_dtype="float32",
    )
    res = separate_stack(x, cfg, progress=False)
    tol = 1e-4 * float(np.ptp(x))
    np.testing.assert_allclose(res.surface.reshape(24, -1), s_ref, atol=tol)
    np.testing.assert_allclose(res.particles.reshape(24, -1), p_ref, atol=tol)


@pytest.mark.parametrize("method", ["snapshots", "rsvd"])
def test_chain_medians_are_computed_once_per_block_and_mode_set(monkeypatch, method):
    """The chain's medians are kept between passes: per block, one per mode set plus the noise
    level's, whatever the number of passes."""
    import lffsi_jax.separate._robust as robust

    calls = []
    real = robust._median
    monkeypatch.setattr(robust, "_median", lambda a: calls.append(a.shape) or real(a))
    x = X[:, :20, :30]
    cfg = SeparateSettings(
        modes=3, iterations=3, method=method, block_size=250, out_dtype="float32"
    )
    res = separate_stack(x, cfg, progress=False)
    blocks = -(-600 // 250)
    assert len(calls) == blocks * (3 + 1 + 1)  # before: 11 (snapshots), 23 (rSVD)
    if method == "snapshots":  # the dense reference's modes (rSVD's are its own)
        _, p_ref = reference(x, 3, 3, 1.0)
        tol = 1e-4 * float(np.ptp(x))
        np.testing.assert_allclose(res.particles.reshape(len(x), -1), p_ref, atol=tol)


def _scores(p_est, s_est, data_range):
    j = np.asarray
    return (
        float(np.mean(j(q_star(PART, p_est)))),
        float(np.mean(j(ssim(PART, p_est, data_range)))),
        float(np.mean(j(ssim(SURF, s_est, data_range)))),
    )


def test_robust_beats_plain_pod_and_reaches_the_noise_floor():
    """Depth-moving plate + particles with a temporal mean. Measured (seed 0, K = 3): plain POD
    q* 0.931, particle SSIM 0.898, surface SSIM 0.948; robust 0.946 / 0.965 / 0.977; noise floor
    (truth + the frames' own noise) 0.969 / 0.934 / 0.972.

    Margins are about half the measured gaps."""
    rng = float((PART + SURF).max())
    plain = separate_stack(X, SeparateSettings(modes=3, algorithm="pod"), progress=False)
    robust = separate_stack(X, SeparateSettings(modes=3), progress=False)
    noise = X - PART - SURF
    fq, fp, fs = _scores(PART + noise, SURF + noise, rng)
    pq, pp, ps = _scores(plain.particles, plain.surface, rng)
    rq, rp, rs = _scores(robust.particles, robust.surface, rng)
    assert rq > pq + 0.008 and rp > pp + 0.035 and rs > ps + 0.015
    assert rq > fq - 0.03 and rp > fp - 0.01 and rs > fs - 0.01  # near the noise floor …
    assert pq < fq - 0.03 and pp < fp - 0.01  # … which plain POD misses
    uq, up, _ = _scores(X, X, rng)  # the unprocessed frames as "particles" fail the same bar
    assert uq < fq - 0.03 and up < fp - 0.01


@pytest.mark.parametrize(
    "kw, msg",
    [
        ({"modes": 0}, "SeparateSettings.modes"),
        ({"modes": "all"}, "SeparateSettings.modes"),
        ({"rule": "elbow"}, "SeparateSettings.rule"),
        ({"algorithm": "rpca"}, "SeparateSettings.algorithm"),
        ({"method": "svd"}, "SeparateSettings.method"),
        ({"iterations": -1}, "SeparateSettings.iterations"),
        ({"threshold": -0.5}, "SeparateSettings.threshold"),
        ({"threshold": "x"}, "SeparateSettings.threshold"),
        ({"power_iters": 1.5}, "SeparateSettings.power_iters"),
        ({"block_size": 0}, "SeparateSettings.block_size"),
        ({"out_dtype": "uint8"}, "SeparateSettings.out_dtype"),
        ({"seed": -1}, "SeparateSettings.seed"),
        ({"renormalise": "yes"}, "SeparateSettings.renormalise"),
    ],
)
def test_settings_validation_names_the_setting(kw, msg):
    with pytest.raises(ValueError, match=msg):
        SeparateSettings(**kw)
    with pytest.raises(ValueError, match="settings: expected a SeparateSettings"):
        # our message, not the test-time type checker's (jaxtyping hook wraps the function)
        inspect.unwrap(separate_stack)(X, {"modes": 3})


def test_cli_robust_default_writes_the_same_files(tmp_path, capsys):
    x = np.rint(1000 * X[:, :24, :32]).clip(0).astype(np.uint16)
    write_stack(tmp_path / "in.tif", x)
    out = tmp_path / "out"
    assert (
        main(
            [
                "separate",
                str(tmp_path / "in.tif"),
                "--out",
                str(out),
                "--modes",
                "3",
                "--threshold",
                "0.5",
                "--no-progress",
            ]
        )
        == 0
    )
    assert {p.name for p in out.iterdir()} == {
        "surface.tif",
        "particles.tif",
        "spectrum.csv",
        "spectrum.npy",
        "spectrum.png",
        "report.md",
    }
    p_ref = reference(x.astype(np.float32), 3, 3, 0.5)[1]
    got = tifffile.imread(out / "particles.tif")
    assert got.dtype == np.uint16
    assert np.max(np.abs(got.reshape(x.shape[0], -1) - np.rint(p_ref))) <= 1.0
    assert "robust (3 re-estimations" in (out / "report.md").read_text()
    assert main(["separate", str(tmp_path / "in.tif"), "--out", str(out), "--threshold", "-1"]) == 1
    assert "--threshold" in capsys.readouterr().err
