"""MambaPlace and the Text2Loc baseline in JAX/Flax NNX: text-to-point-cloud place recognition."""

__version__ = "0.1.0"
