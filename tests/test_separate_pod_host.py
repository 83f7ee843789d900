"""``separate.pod`` does not copy a NumPy stack to the device: an aligned float32 one is used in
place, a large other one streams in pixel blocks; the same modes as the in-memory passes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lffsi_jax.separate._pod as pod_module
from lffsi_jax.separate import pod


def _stack():
    rng = np.random.default_rng(4)
    n, h, w = 30, 24, 20
    t = np.linspace(0, 2 * np.pi, n)
    modes = rng.standard_normal((3, h * w))
    amp = np.stack([10 * np.sin(t), 4 * np.cos(2 * t), 2 * np.sin(3 * t)], 1)
    return (amp @ modes + 0.1 * rng.standard_normal((n, h * w))).reshape(n, h, w).astype(np.float32)


def _aligned(x: np.ndarray, offset: int = 0) -> np.ndarray:
    """A float32 copy of ``x`` whose buffer starts ``offset`` bytes past a 64-byte boundary."""
    buf = np.empty(x.size + 32, np.float32)
    start = ((-buf.ctypes.data % 64) + offset) // 4
    out = buf[start : start + x.size].reshape(x.shape)
    out[...] = x
    return out


@pytest.mark.parametrize("method", ["snapshots", "rsvd"])
def test_large_numpy_stack_streams_with_the_in_memory_modes(monkeypatch, method):
    x = _aligned(_stack(), offset=16)  # not used in place (an aligned one would be)
    key = jax.random.key(0)
    kw = {"method": method, "rank": 4, "key": key, "power_iters": 4}
    ref = pod(jnp.asarray(x), **kw)  # a device array: the in-memory passes
    calls = []
    real = pod_module.pod_stream
    monkeypatch.setattr(pod_module, "pod_stream", lambda *a, **k: calls.append(1) or real(*a, **k))
    monkeypatch.setattr(pod_module, "HOST_STREAM_BYTES", 0)
    got = pod(x, **kw)
    assert calls == [1]
    np.testing.assert_allclose(np.asarray(got.sigma)[:3], np.asarray(ref.sigma)[:3], rtol=1e-5)
    dots = np.abs(np.sum(np.asarray(got.temporal)[:, :3] * np.asarray(ref.temporal)[:, :3], 0))
    np.testing.assert_allclose(dots, 1.0, atol=1e-5)
    # against the dense SVD of the centred-free matrix (POD of the raw frames)
    sv = np.linalg.svd(x.reshape(len(x), -1).astype(np.float64), compute_uv=False)
    np.testing.assert_allclose(np.asarray(got.sigma)[:3], sv[:3], rtol=1e-4)


def test_aligned_numpy_stack_is_used_in_place(monkeypatch, tmp_path):
    x = _stack()
    key = jax.random.key(0)
    kw = {"method": "rsvd", "rank": 4, "key": key}
    ref = pod(jnp.asarray(x), **kw)
    a, b = _aligned(x), _aligned(x, offset=16)
    # the premise: JAX's CPU client aliases the aligned buffer and copies the other one
    assert jax.device_put(a).unsafe_buffer_pointer() == a.ctypes.data
    assert jax.device_put(b).unsafe_buffer_pointer() != b.ctypes.data
    assert pod_module._aliased(a) and not pod_module._aliased(b)
    np.save(tmp_path / "x.npy", x)  # .npy pads its header to 64 bytes: a memory map aliases
    assert pod_module._aliased(np.load(tmp_path / "x.npy", mmap_mode="r"))
    monkeypatch.setattr(pod_module, "HOST_STREAM_BYTES", 0)  # b streams, a does not
    streamed = []
    real = pod_module.pod_stream
    monkeypatch.setattr(
        pod_module, "pod_stream", lambda *a_, **k: streamed.append(1) or real(*a_, **k)
    )
    got = pod(a, **kw)
    assert streamed == []
    np.testing.assert_allclose(np.asarray(got.sigma), np.asarray(ref.sigma), rtol=1e-6)
    pod(b, **kw)
    assert streamed == [1]
    bad = _aligned(x)
    bad[3, 2, 1] = np.nan
    bad[5] = 0.0
    with pytest.raises(ValueError, match=r"frames \[3\] hold NaN"):
        pod(bad, **kw)
    bad[3] = 1.0
    with pytest.raises(ValueError, match=r"frames \[5\] are all zero"):
        pod(bad, **kw)
