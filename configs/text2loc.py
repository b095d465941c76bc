"""The `text2loc` family (see DESIGN.md). `--config configs/text2loc.py:SIZE`, SIZE tiny | small | paper."""

from mambaplace_jax.config import base_config


def get_config(size: str = "small"):
    return base_config("text2loc", size)
