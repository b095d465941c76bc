"""The `mambaplace` family: the paper's model (README.md, "Model families and configs").

`--config configs/mambaplace.py:SIZE`, SIZE tiny | small | paper.
"""

from mambaplace_jax.config import base_config


def get_config(size: str = "small"):
    return base_config("mambaplace", size)
