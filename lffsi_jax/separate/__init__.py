"""POD separation of surface and particle images: randomized SVD, streamed method of snapshots,
automatic mode count, robust separation, separation-quality metrics, the out-of-core driver
:func:`separate_stack` with its :class:`SeparateSettings`."""

from lffsi_jax.separate._driver import Separation, separate_stack, separate_stream
from lffsi_jax.separate._methods import DEFAULT_MAX_MODES, METHODS, choose_method
from lffsi_jax.separate._metrics import mse, psnr, psnr_eq4, q_star, ssim
from lffsi_jax.separate._pod import check_frames, pod
from lffsi_jax.separate._result import POD
from lffsi_jax.separate._robust import clean_block, robust_split_block
from lffsi_jax.separate._rsvd import rsvd
from lffsi_jax.separate._select import RULES, bulk_level, gavish_donoho_omega, select_modes
from lffsi_jax.separate._separate import separate, split_block
from lffsi_jax.separate._settings import ALGORITHMS, SeparateSettings
from lffsi_jax.separate._snapshots import gram, pod_from_gram, snapshots
from lffsi_jax.separate._stream import auto_block_size, pod_stream

__all__ = [
    "ALGORITHMS",
    "DEFAULT_MAX_MODES",
    "METHODS",
    "POD",
    "RULES",
    "SeparateSettings",
    "Separation",
    "auto_block_size",
    "bulk_level",
    "check_frames",
    "choose_method",
    "clean_block",
    "gavish_donoho_omega",
    "gram",
    "mse",
    "pod",
    "pod_from_gram",
    "pod_stream",
    "psnr",
    "psnr_eq4",
    "q_star",
    "robust_split_block",
    "rsvd",
    "select_modes",
    "separate",
    "separate_stack",
    "separate_stream",
    "snapshots",
    "split_block",
    "ssim",
]
