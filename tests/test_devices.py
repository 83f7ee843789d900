"""Work split over several devices (``lffsi_jax._devices``) gives the one-device results.

This process has one CPU device (its backend is up before a test could split it), so the
split runs in a child process with ``JAX_NUM_CPU_DEVICES=2``: ``device_map`` against
``lax.map`` there, and the disparities of 5 views and a 3D PIV pair (its windows in 4 chunks)
written back and compared with the same calls here, on one device.
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from scipy import ndimage

from lffsi_jax._devices import _quota_cores, device_map, usable_cores, use_host_cores
from lffsi_jax.correlate import piv3d
from lffsi_jax.structure import measure_disparities


def views():
    """A 40×56 px speckle reference and 5 views Fourier-shifted by up to 1.7 px (row, col)."""
    rng = np.random.default_rng(3)
    img = ndimage.gaussian_filter(rng.uniform(size=(40, 56)) ** 8, 1.5)
    shifts = np.array([[0.4, -0.9], [-1.2, 0.3], [0.8, 1.1], [-0.5, -1.7], [1.3, 0.6]])
    f = np.fft.fft2(img)
    v = np.stack([np.real(np.fft.ifft2(ndimage.fourier_shift(f, s))) for s in shifts])
    return img.astype(np.float32), v.astype(np.float32), shifts


def volumes():
    """A 40³ particle volume and its copy shifted by (0.6, -1.3, 0.9) voxels (z, y, x)."""
    rng = np.random.default_rng(5)
    a = ndimage.gaussian_filter(rng.uniform(size=(40, 40, 40)) ** 12, 1.0)
    b = ndimage.shift(a, (0.6, -1.3, 0.9), order=3, mode="wrap")
    return a.astype(np.float32), b.astype(np.float32)


_KW = dict(windows=(16, 16), overlaps=(8, 8))
_PIV = dict(windows=(16, 16), overlaps=(8, 8), window_batch=8)

_CHILD = (
    "import numpy as np\nfrom scipy import ndimage\n"
    + inspect.getsource(views)
    + inspect.getsource(volumes)
    + textwrap.dedent(
        """
    import json
    import sys
    import jax, jax.numpy as jnp
    from jax import lax
    from lffsi_jax._devices import device_map
    from lffsi_jax.correlate import piv3d
    from lffsi_jax.structure import measure_disparities

    out = {"n_devices": jax.local_device_count()}
    x = jnp.arange(7 * 3, dtype=jnp.float32).reshape(7, 3)
    c = jnp.asarray([1.0, -2.0, 0.5])
    fn = lambda r: {"dot": jnp.dot(r, c), "exp": jnp.exp(r / 20) * c}  # closes over c
    for b in (None, 2):
        got = jax.jit(lambda x: device_map(fn, x, batch_size=b))(x)
        want = lax.map(fn, x)
        out[f"map_err_{b}"] = max(float(jnp.max(jnp.abs(got[k] - want[k]))) for k in want)
        out[f"map_shape_{b}"] = list(got["exp"].shape)
    ref, v, _ = views()
    d = measure_disparities(ref, v, batch_size=None, windows=(16, 16), overlaps=(8, 8))
    a, b = volumes()
    p = piv3d(a, b, windows=(16, 16), overlaps=(8, 8), window_batch=8)
    np.savez(
        sys.argv[1],
        disparity=d.disparity, snr=d.snr, valid=d.valid,
        piv=p.displacement, piv_valid=p.valid,
        info=np.asarray(json.dumps(out)),
    )
    """
    )
)


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    """The child's results with JAX split into 2 CPU devices."""
    path = tmp_path_factory.mktemp("devices") / "two.npz"
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="2", JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path)], env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = dict(np.load(path))
    res["info"] = json.loads(str(res["info"]))
    return res


def test_device_map_is_lax_map_on_two_devices(two_devices):
    """``device_map`` over 7 items (padded to 8) on 2 devices: the ``lax.map`` pytree, shapes
    and values (a closed-over array reaches both devices; with and without a batch size)."""
    info = two_devices["info"]
    assert info["n_devices"] == 2
    for b in (None, 2):
        assert info[f"map_shape_{b}"] == [7, 3]
        assert info[f"map_err_{b}"] < 1e-6


def test_device_map_on_one_device_is_lax_map():
    x = jnp.linspace(-1.0, 1.0, 12).reshape(4, 3)
    got = jax.jit(lambda x: device_map(lambda r: jnp.sin(r) * 2, x, batch_size=3))(x)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(lax.map(lambda r: jnp.sin(r) * 2, x)))
    assert jax.local_device_count() == 1
    assert use_host_cores(2) == 1  # the backend is up: nothing changes, and it says so


def test_disparities_on_two_devices_equal_one(two_devices):
    """The views split over 2 devices: every view's disparity, SNR and flag as on one device,
    and they are a real measurement (the applied shifts to 0.05 px)."""
    ref, v, shifts = views()
    one = measure_disparities(ref, v, batch_size=None, **_KW)
    d1 = np.asarray(one.disparity)
    ok = np.asarray(one.valid)
    assert ok.mean() > 0.5
    err = np.where(ok[..., None], d1 - shifts[None, :, ::-1], np.nan)
    assert np.nanmedian(np.abs(err)) < 0.05
    np.testing.assert_array_equal(two_devices["valid"], ok)
    np.testing.assert_allclose(two_devices["disparity"], d1, atol=1e-6)
    np.testing.assert_allclose(two_devices["snr"], np.asarray(one.snr), rtol=2e-5)


def test_piv3d_on_two_devices_equals_one(two_devices):
    """3D PIV whose window chunks run on 2 devices: the one-device field, which reads the
    applied shift (0.6, -1.3, 0.9) voxels to 0.05."""
    a, b = volumes()
    one = piv3d(a, b, **_PIV)
    d1, ok = np.asarray(one.displacement), np.asarray(one.valid)
    assert ok.mean() > 0.8
    err = np.abs(d1[ok] - np.array([0.6, -1.3, 0.9]))
    assert np.median(err) < 0.05
    np.testing.assert_array_equal(two_devices["piv_valid"], ok)
    np.testing.assert_allclose(two_devices["piv"], d1, atol=1e-5)


@pytest.mark.parametrize(
    ("env", "call", "want"),
    [(None, "use_host_cores(2)", 2), ("1", "use_host_cores()", 1), ("3", "use_host_cores()", 3)],
)
def test_import_leaves_the_cpu_split_open(env, call, want):
    """Importing the package (and the CLI) starts no JAX backend, so ``use_host_cores`` still
    takes effect afterwards; ``JAX_NUM_CPU_DEVICES`` in the environment wins over the default."""
    code = (
        "import lffsi_jax, lffsi_jax.cli.main\n"
        "from jax._src import xla_bridge\n"
        "assert not xla_bridge._backends, 'importing lffsi_jax started a JAX backend'\n"
        f"print(lffsi_jax.{call})\n"
    )
    env_ = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    if env is not None:
        env_["JAX_NUM_CPU_DEVICES"] = env
    proc = subprocess.run([sys.executable, "-c", code], env=env_, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split()[-1] == str(want)


def test_cgroup_quota_caps_the_cores():
    """A container's CPU quota caps the split (its affinity lists the host's cores)."""
    assert _quota_cores("200000 100000\n") == 2
    assert _quota_cores("150000 100000") == 2  # 1.5 cores: both are used in part
    assert _quota_cores("50000 100000") == 1
    assert _quota_cores("max 100000") is None
    assert 1 <= usable_cores() <= (os.cpu_count() or 1)
