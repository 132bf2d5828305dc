"""JAX persistent compilation cache setup (one place for every entry point)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def enable(cache_dir: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache and return its directory.

    The directory is `cache_dir`, else `$ARMS_JAX_CACHE`, else
    `<tmp>/arms_jax_cache`. Small and fast compiles are cached too, since the
    project's many small jitted functions add up.
    """
    import jax

    d = Path(cache_dir or os.environ.get("ARMS_JAX_CACHE") or Path(tempfile.gettempdir()) / "arms_jax_cache")
    d.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return d
