"""Test-wide settings: small CPU compiles, no network, a persistent compile cache."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
# Two host devices so the data-parallel path is exercised on CPU (must be set before jax starts).
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

_cache = os.path.join(os.path.expanduser("~"), ".cache", "mambaplace-jax-tests-xla")
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_city(tmp_path_factory):
    """The tiny synthetic city, generated once per test session."""
    from mambaplace_jax.data import synthetic

    path, _ = synthetic.generate_dataset(tmp_path_factory.mktemp("city") / "tiny", "tiny", 0,
                                         progress=False)
    return path
