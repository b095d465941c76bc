"""The `text2loc` family: the Text2Loc baseline (README.md, "Model families and configs").

`--config configs/text2loc.py:SIZE`, SIZE tiny | small | paper.
"""

from mambaplace_jax.config import base_config


def get_config(size: str = "small"):
    return base_config("text2loc", size)
