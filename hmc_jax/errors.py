"""Every exception hmc_jax raises on purpose, one per layer. All subclass ValueError, so
a caller can catch either; the command line turns any of them into exit code 2 with
its message (which names the key or argument, the value and what is allowed)."""
from __future__ import annotations


class HmcError(ValueError):
    """Base class of hmc_jax input errors."""


class StudyError(HmcError):
    """A study file (or its Python equivalent) is invalid.

    The message names the key, the offending value and what is allowed.
    """


class GrayIdInputError(HmcError):
    """Bad shapes or configuration passed to the identifier (raised at trace time)."""


class LMIInputError(HmcError):
    """Bad shapes or values passed to the LMI layer."""


class SamplingError(HmcError):
    """Bad draw indices, seed or design size asked of the campaign sampler."""


class CampaignError(HmcError):
    """Bad campaign input, or a folder that holds another campaign or none."""


class AnalysisError(HmcError):
    """A folder or table that cannot be analysed, or a bad statistics argument."""


class CampaignIncomplete(RuntimeError):
    """Not an input error (exit 1, not 2): chunks a Dask cluster could not run (their
    workers kept dying); the folder holds every other chunk and the same command resumes."""
