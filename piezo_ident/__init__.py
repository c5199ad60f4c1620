"""piezo-ident: identification and IMC control of piezoelectric micropositioners.

The package implements the method of Rakotondrabe et al., "Feedforward and
IMC-feedback control of a nonlinear 2-DOF piezoactuator": a Prandtl-Ishlinskii
hysteresis model and its exact inverse, a linear dynamic part D(s) with
D(0) = 1, an internal-model controller, and closed-loop validation on the
coupled nonlinear plant.

Heavy dependencies (scipy, cvxpy, control, matplotlib) are imported by the
modules that need them, never here, so that ``import piezo_ident`` is cheap.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
