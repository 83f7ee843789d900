"""Out-of-core drivers: every stack format equals the in-memory result; bad inputs; the CLI."""

from __future__ import annotations

import subprocess
import sys

import jax
import numpy as np
import pytest
import tifffile
import zarr

from lffsi_jax.cli.main import main
from lffsi_jax.io.stacks import StackWriter, open_stack, write_stack
from lffsi_jax.separate import pod, pod_stream, select_modes, separate, separate_stream

N, H, W = 30, 20, 24


def scene(seed=0, dtype=np.uint16):
    """A moving-pattern 'surface' (3 temporal modes) + sparse bright 'particles', integer valued."""
    rng = np.random.default_rng(seed)
    t = np.arange(N)[:, None, None]
    base = rng.random((3, H, W))
    x = 800 + 400 * base[0] + 200 * np.sin(t / 3) * base[1] + 100 * np.cos(t / 5) * base[2]
    x = x + 3000 * (rng.random((N, H, W)) < 0.01)
    return np.rint(x).astype(dtype)


def formats(tmp_path, x):
    (tmp_path / "folder").mkdir()
    for i, f in enumerate(x):
        tifffile.imwrite(tmp_path / "folder" / f"f{i:04d}.tif", f)
    tifffile.imwrite(tmp_path / "multi.tif", x, photometric="minisblack")
    tifffile.imwrite(tmp_path / "zlib.tif", x, photometric="minisblack", compression="zlib")
    np.save(tmp_path / "stack.npy", x)
    z = zarr.open_array(
        str(tmp_path / "stack.zarr"), mode="w", shape=x.shape, chunks=(8, 7, W), dtype=x.dtype
    )
    z[:] = x
    return ["folder", "multi.tif", "zlib.tif", "stack.npy", "stack.zarr"]


def test_readers_roundtrip(tmp_path):
    x = scene()
    for name in formats(tmp_path, x):
        s = open_stack(tmp_path / name)
        assert s.shape == x.shape and s.dtype == x.dtype, name
        np.testing.assert_array_equal(s.read_frames(3, 9), x[3:9])
        np.testing.assert_array_equal(s.read_pixels(17, 101), x.reshape(N, -1)[:, 17:101])


def test_writer_pixel_blocks_and_atomicity(tmp_path):
    x = scene()
    with StackWriter(tmp_path / "o.tif", x.shape, x.dtype) as w:
        for p in range(0, H * W, 100):
            w.write_pixels(p, x.reshape(N, -1)[:, p : p + 100])
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "o.tif"), x)
    with pytest.raises(RuntimeError), StackWriter(tmp_path / "fail.tif", x.shape, x.dtype) as w:
        w.write_frames(0, x[:3])
        raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.tif"]  # no partial or temp file


@pytest.mark.parametrize("method", ["snapshots", "rsvd"])
def test_streaming_equals_in_memory(tmp_path, method):
    x = scene()
    key = jax.random.key(3)
    ref = pod(
        x.astype(np.float32), method=method, rank=None if method == "snapshots" else 4, key=key
    )
    k = 3  # with rSVD the driver sketches rank k: the in-memory reference must too
    ref_k = (
        ref if method == "snapshots" else pod(x.astype(np.float32), method=method, rank=k, key=key)
    )
    s_ref, p_ref = (np.asarray(a) for a in separate(x.astype(np.float32), ref_k.temporal[:, :k]))
    names = formats(tmp_path, x)
    for name in names if method == "snapshots" else ["multi.tif", "stack.npy"]:
        res = pod_stream(
            tmp_path / name,
            method=method,
            rank=None if method == "snapshots" else 4,
            key=key,
            block_size=97,
            progress=False,
        )
        # same float32 arithmetic on other block boundaries: rounding-level differences only
        np.testing.assert_allclose(np.asarray(res.sigma[:4]), np.asarray(ref.sigma[:4]), rtol=2e-5)
        out = tmp_path / f"out_{name}"
        sep = separate_stream(
            tmp_path / name,
            out,
            modes=k,
            method=method,
            key=key,
            block_size=97,
            out_dtype="float32",
            progress=False,
        )
        s, p = tifffile.imread(sep.surface), tifffile.imread(sep.particles)
        # intensities ~1e3: 1e-2 absolute is float32 rounding of the reconstruction
        np.testing.assert_allclose(s, s_ref, atol=2e-2)
        np.testing.assert_allclose(p, p_ref, atol=2e-2)


def test_integer_output_and_auto_modes(tmp_path):
    x = scene()
    sep = separate_stream(
        write_stack(tmp_path / "in.tif", x), tmp_path / "o", progress=False, key=jax.random.key(0)
    )
    ref = pod(x.astype(np.float32))
    assert sep.k == select_modes(ref, "knee") and sep.k >= 1
    s_ref, p_ref = (np.asarray(a) for a in separate(x.astype(np.float32), ref.temporal[:, : sep.k]))
    s, p = tifffile.imread(sep.surface), tifffile.imread(sep.particles)
    assert s.dtype == np.uint16 and p.dtype == np.uint16
    # rounding to integers: at most 1 count from the float result
    assert np.max(np.abs(s.astype(float) - np.clip(s_ref, 0, 65535))) <= 1.0
    assert np.max(np.abs(p.astype(float) - p_ref)) <= 1.0


def test_renormalise(tmp_path):
    x = scene()
    sep = separate_stream(
        write_stack(tmp_path / "in.tif", x),
        tmp_path / "o",
        modes=2,
        renormalise=True,
        out_dtype="float32",
        progress=False,
    )
    p = tifffile.imread(sep.particles)
    assert p.max() == pytest.approx(
        float(x.max()), rel=1e-5
    )  # particle peak mapped onto input peak


def bad_inputs(tmp_path):
    x = scene().astype(np.float32)
    (tmp_path / "shapes").mkdir()
    tifffile.imwrite(tmp_path / "shapes" / "a.tif", x[0])
    tifffile.imwrite(tmp_path / "shapes" / "b.tif", x[1, :10])
    write_stack(tmp_path / "one.tif", x[:1])
    nan = x.copy()
    nan[4, 2, 3] = np.nan
    write_stack(tmp_path / "nan.tif", nan)
    zero = x.copy()
    zero[6] = 0
    write_stack(tmp_path / "zero.tif", zero)
    write_stack(tmp_path / "ok.tif", x)
    return [
        ("shapes", {}, "b.tif: frame of shape"),
        ("one.tif", {}, "at least 2 frames"),
        ("nan.tif", {}, r"frames \[4\] hold NaN"),
        ("zero.tif", {}, r"frames \[6\] are all zero"),
        ("ok.tif", {"modes": N}, "only 30 frames"),
    ]


def test_bad_inputs_raise_and_write_nothing(tmp_path):
    for name, kw, msg in bad_inputs(tmp_path):
        out = tmp_path / f"out_{name}"
        with pytest.raises(ValueError, match=msg) as err:
            separate_stream(tmp_path / name, out, progress=False, block_size=50, **kw)
        assert name.split(".")[0] in str(err.value)  # the message names the input
        assert not out.exists() or not any(out.iterdir()), name


def test_cli_end_to_end(tmp_path, capsys):
    x = scene()
    write_stack(tmp_path / "in.tif", x)
    out = tmp_path / "out"
    argv = [
        "separate",
        str(tmp_path / "in.tif"),
        "--out",
        str(out),
        "--modes",
        "3",
        "--method",
        "snapshots",
        "--block-size",
        "128",
        "--algorithm",
        "pod",
        "--no-progress",
    ]
    assert main(argv) == 0
    assert {p.name for p in out.iterdir()} == {
        "surface.tif",
        "particles.tif",
        "spectrum.csv",
        "spectrum.npy",
        "spectrum.png",
        "report.md",
    }
    ref = pod(x.astype(np.float32))
    spec = np.loadtxt(out / "spectrum.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(
        spec[:, 1], np.asarray(ref.sigma), rtol=1e-5
    )  # σ written as computed
    s_ref = np.asarray(separate(x.astype(np.float32), ref.temporal[:, :3])[0])
    assert np.max(np.abs(tifffile.imread(out / "surface.tif") - np.clip(s_ref, 0, 65535))) <= 1.0
    assert "K = 3" in (out / "report.md").read_text()
    assert main([*argv[:-7], "--modes", "x"]) == 1
    assert "--modes" in capsys.readouterr().err
    # the console script itself (one subprocess): help lists the command
    r = subprocess.run(
        [sys.executable, "-m", "lffsi_jax.cli.main", "separate", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and "--modes" in r.stdout
