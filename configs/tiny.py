"""Tests: the `mambaplace` model at tiny sizes on the tiny synthetic city (trains in seconds)."""

from mambaplace_jax.config import base_config


def get_config(family: str = "mambaplace"):
    return base_config(family, "tiny")
