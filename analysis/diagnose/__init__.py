"""Diagnosis of measured data against the nominal model: what the simulation gets wrong and why.

``compare`` (channel errors, spectra, transfer functions, modes, residual correlations), ``model``
(a nominal model with optional extensions, simulated fast on the measured inputs), ``candidates``
(the library of model extensions, fitted on the first part of the data and judged on the rest),
``run`` (the whole diagnosis), ``report`` (HTML + PNG) and ``damper_test`` (a damper test alone).
"""

from analysis.diagnose.run import Diagnosis, diagnose

__all__ = ["Diagnosis", "diagnose"]
