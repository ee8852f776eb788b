"""Noise characterisation: Allan deviation, noise terms, Gauss-Markov models, nominal design point."""

from host.noise.allan import AllanResult, allan_deviation

__all__ = ["AllanResult", "allan_deviation"]
