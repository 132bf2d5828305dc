"""Shared pieces of the benchmark scripts: hardware description, timing, table output."""
from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from arms_jax.plumbing.metrics_log import JsonlWriter


def int_list(text, flag: str, least: int = 1) -> list[int]:
    """A comma list flag, e.g. --batch "32,64" -> [32, 64] (ConfigError naming `flag` unless every
    entry is an integer >= `least`)."""
    from arms_jax.plumbing.errors import ConfigError
    try:
        out = [int(b) for b in str(text).split(",") if b.strip()]
    except ValueError:
        out = []
    if not out or min(out) < least:
        raise ConfigError(f"{flag}: expected a comma list of integers >= {least}, got {text!r}")
    return out


def hardware() -> str:
    """One line naming the accelerator (or CPU), core count and software versions."""
    import os

    import jax
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform)
    cpu = platform.processor() or platform.machine()
    return (f"{dev.platform}:{kind} x{jax.device_count()} | host {cpu}, {os.cpu_count()} cores | "
            f"jax {jax.__version__}")


def time_call(fn: Callable[[], Any], *, warmup: int = 1, repeats: int = 5) -> list[float]:
    """Seconds per call of `fn` (which must block until its work is done), after warm-up."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """Rows of dicts as a Markdown table (floats with 4 significant digits)."""
    if not rows:
        return "(no rows)\n"
    cols = list(columns or dict.fromkeys(k for r in rows for k in r))   # every row's keys, first seen first

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_results(out_dir: str | Path, name: str, rows: Sequence[dict[str, Any]], header: str = "") -> Path:
    """Write `<out_dir>/<name>.md` (hardware line + table) and `<name>.jsonl`; print the table."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    hw = hardware()
    table = markdown_table(rows)
    text = f"# bench {name}\n\n{header}\nHardware: {hw}\n\n{table}"
    (out / f"{name}.md").write_text(text)
    with JsonlWriter(out / f"{name}.jsonl", mode="w") as w:
        for r in rows:
            w.write(r, hardware=hw, bench=name)
    print(text)
    return out / f"{name}.md"


def add_speedups(rows: list[dict], key: str, group: tuple[str, ...]) -> None:
    """rows[i]["speedup"] = `key` (a time) of the first row with the same `group` values / this row's.

    The side-by-side ratio of a bench table: the first variant listed (e.g. the first --attention
    value, the first --contact-budget) is 1.
    """
    first: dict = {}
    for r in rows:
        g = tuple(r[c] for c in group)
        first.setdefault(g, r[key])
        r["speedup"] = first[g] / r[key]
