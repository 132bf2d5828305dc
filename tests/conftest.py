"""Shared test setup: fp32 on CPU, a persistent compilation cache in a temp dir."""
from __future__ import annotations

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("ARMS_PROGRESS", "0")
os.environ.setdefault("ARMS_JAX_CACHE", os.path.join(tempfile.gettempdir(), "arms_jax_test_cache"))

from arms_jax.plumbing import compile_cache  # noqa: E402

compile_cache.enable()
