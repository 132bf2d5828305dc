"""JAX persistent compilation cache setup (one place for every entry point)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


# Skipping LLVM's expensive optimisation passes on XLA:CPU: on an idle 2-core host a batched
# 100-tick oracle chunk (env + camera + contact queries, batch 4) compiled in 73 s instead of
# 77 s and ran in 9.0 s instead of 10.6 s (docs/BENCHMARKS.md, "CPU compile flag").
CPU_COMPILE_FLAG = "--xla_llvm_disable_expensive_passes=true"


def _cpu_only() -> bool:
    """True when JAX will run on the CPU alone: JAX_PLATFORMS says so, or no GPU plugin is installed."""
    plats = os.environ.get("JAX_PLATFORMS", "").strip().lower()
    if plats:
        return plats == "cpu"
    from importlib import metadata
    names = {(d.metadata["Name"] or "").lower() for d in metadata.distributions()}
    return not any(n.startswith(("jax-cuda", "jax_cuda", "jax-rocm", "jax_rocm")) or n == "jaxlib-cuda"
                   for n in names)


def fast_cpu_compile() -> bool:
    """Add CPU_COMPILE_FLAG to XLA_FLAGS when running on the CPU only (before the backend starts).

    `ARMS_CPU_FAST_COMPILE=0` keeps XLA's defaults. Returns whether the flag is in effect.
    The flag only changes how hard LLVM optimises the generated CPU code, not the program.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_llvm_disable_expensive_passes" in flags:
        return CPU_COMPILE_FLAG in flags
    if os.environ.get("ARMS_CPU_FAST_COMPILE", "1") == "0" or not _cpu_only():
        return False
    from jax._src import xla_bridge
    started = getattr(xla_bridge, "backends_are_initialized", lambda: False)()
    if started:  # XLA_FLAGS is read once, when the first backend starts
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + CPU_COMPILE_FLAG).strip()
    return True


def enable(cache_dir: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache (and `fast_cpu_compile`) and return its directory.

    The directory is `cache_dir`, else `$ARMS_JAX_CACHE`, else
    `<tmp>/arms_jax_cache`. Small and fast compiles are cached too, since the
    project's many small jitted functions add up.
    """
    import jax

    fast_cpu_compile()
    d = Path(cache_dir or os.environ.get("ARMS_JAX_CACHE") or Path(tempfile.gettempdir()) / "arms_jax_cache")
    d.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return d
