"""Paper studies built on the stages (above the kernels): the Section 5.2 vortex-ring study
(Fig. 7: velocity error with and without the structure, beside the ideal solution)."""

from lffsi_jax.studies._vortex_ring import StudyConfig, run_study

__all__ = ["StudyConfig", "run_study"]
