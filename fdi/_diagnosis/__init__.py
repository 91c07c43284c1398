"""Differentiable diagnosis: the closed-loop forward model, fault signatures, fault-size
estimation, detector design on a validation sweep, and online adaptation."""
