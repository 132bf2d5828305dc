"""Shared test setup: fp32 on CPU, a persistent compilation cache in a temp dir."""
from __future__ import annotations

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("ARMS_PROGRESS", "0")
os.environ.setdefault("ARMS_JAX_CACHE", os.path.join(tempfile.gettempdir(), "arms_jax_test_cache"))

from arms_jax.plumbing import compile_cache  # noqa: E402

compile_cache.enable()


import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop each module's in-memory jit caches when it ends (the persistent cache keeps them on
    disk): the whole suite in one process otherwise holds every program it ever compiled."""
    yield
    import jax
    jax.clear_caches()
