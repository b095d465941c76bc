"""MambaPlace and the Text2Loc baseline in JAX/Flax NNX: text-to-point-cloud place recognition.

``from mambaplace_jax import Localizer`` is the Python API of ``mambaplace localize`` (see
``mambaplace_jax.eval.localize.Localizer``). It is imported on first use: importing the package
(or running ``mambaplace --help``) does not import JAX.
"""

import importlib

__version__ = "0.1.0"

# name -> the module that defines it, imported when the name is first asked for
_LAZY = {"Localizer": "mambaplace_jax.eval.localize",
         "CellIndex": "mambaplace_jax.eval.index"}
__all__ = ["Localizer", "CellIndex", "__version__"]


def __getattr__(name):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
