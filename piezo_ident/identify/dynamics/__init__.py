"""Identification of the linear dynamics ``G(s) = K D(s) exp(-s delay_s)`` (D(0) = 1) of an axis.

- :func:`fit_frequency_response`: from a measured frequency response (``frequency``).
- :func:`fit_broadband`: from a chirp, multisine or PRBS recording (``broadband``).
- :class:`DynamicsEstimate`: the result of both, with its MODEL.json section.
- :func:`sample_dynamics`: the exact ZOH model of D(s) with a fractional input delay (``rational``).
- order selection (candidates, BIC, the noise-level stop, the tie rule) in ``orders``.
"""

from piezo_ident.identify.dynamics.broadband import excitation_lines, fit_broadband
from piezo_ident.identify.dynamics.estimate import DynamicsEstimate
from piezo_ident.identify.dynamics.frequency import fit_frequency_response
from piezo_ident.identify.dynamics.rational import sample_dynamics

__all__ = ["DynamicsEstimate", "excitation_lines", "fit_broadband", "fit_frequency_response", "sample_dynamics"]
