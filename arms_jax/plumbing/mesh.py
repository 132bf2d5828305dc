"""Device mesh helpers: one `jax.sharding.Mesh` over all devices with a `data` axis."""
from __future__ import annotations

from typing import Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from arms_jax.plumbing.errors import ConfigError


def make_mesh(fsdp: int = 1, devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """A (`data`, `fsdp`) mesh over `devices` (default: all); `data` = n_devices // fsdp."""
    devs = list(devices if devices is not None else jax.devices())
    if fsdp < 1 or len(devs) % fsdp:
        raise ConfigError(f"fsdp: expected a divisor of the device count {len(devs)}, got {fsdp}")
    grid = np.array(devs).reshape(len(devs) // fsdp, fsdp)
    return Mesh(grid, ("data", "fsdp"))


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Shard the leading (batch) axis over every device of the mesh."""
    return NamedSharding(mesh, P(("data", "fsdp")))


def replicated(mesh: Mesh) -> NamedSharding:
    """Replicate on every device of the mesh."""
    return NamedSharding(mesh, P())


def check_batch(batch: int, mesh: Mesh, field: str = "batch size") -> None:
    """Raise a ConfigError unless `batch` divides evenly across the mesh's devices."""
    n = mesh.devices.size
    if batch <= 0 or batch % n:
        raise ConfigError(f"{field}: expected a positive multiple of the device count {n}, got {batch}")
