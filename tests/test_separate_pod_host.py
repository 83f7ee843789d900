"""``separate.pod`` on a large NumPy stack streams it in pixel blocks instead of copying it to
the device: the same modes as the in-memory passes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lffsi_jax.separate._pod as pod_module
import lffsi_jax.separate._stream as stream_module
from lffsi_jax.separate import pod


def _stack():
    rng = np.random.default_rng(4)
    n, h, w = 30, 24, 20
    t = np.linspace(0, 2 * np.pi, n)
    modes = rng.standard_normal((3, h * w))
    amp = np.stack([10 * np.sin(t), 4 * np.cos(2 * t), 2 * np.sin(3 * t)], 1)
    return (amp @ modes + 0.1 * rng.standard_normal((n, h * w))).reshape(n, h, w).astype(np.float32)


@pytest.mark.parametrize("method", ["snapshots", "rsvd"])
def test_large_numpy_stack_streams_with_the_in_memory_modes(monkeypatch, method):
    x = _stack()
    key = jax.random.key(0)
    kw = {"method": method, "rank": 4, "key": key, "power_iters": 4}
    ref = pod(jnp.asarray(x), **kw)  # a device array: the in-memory passes
    calls = []
    real = stream_module.pod_stream
    monkeypatch.setattr(
        stream_module, "pod_stream", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    monkeypatch.setattr(pod_module, "HOST_STREAM_BYTES", 0)
    got = pod(x, **kw)
    assert calls == [1]
    np.testing.assert_allclose(np.asarray(got.sigma)[:3], np.asarray(ref.sigma)[:3], rtol=1e-5)
    dots = np.abs(np.sum(np.asarray(got.temporal)[:, :3] * np.asarray(ref.temporal)[:, :3], 0))
    np.testing.assert_allclose(dots, 1.0, atol=1e-5)
    # against the dense SVD of the centred-free matrix (POD of the raw frames)
    sv = np.linalg.svd(x.reshape(len(x), -1).astype(np.float64), compute_uv=False)
    np.testing.assert_allclose(np.asarray(got.sigma)[:3], sv[:3], rtol=1e-4)
