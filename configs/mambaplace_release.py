"""The `mambaplace_release` family: the released MambaPlace code (README.md, "Model families and
configs"; what that code does: docs/reference.md, B).

`--config configs/mambaplace_release.py:SIZE`, SIZE tiny | small | paper.
"""

from mambaplace_jax.config import base_config


def get_config(size: str = "small"):
    return base_config("mambaplace_release", size)
