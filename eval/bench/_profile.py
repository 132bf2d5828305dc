"""Where a jitted step spends its time: a `jax.profiler` trace of a few calls, summed by kernel kind.

    python -m eval.bench model --mode train --presets base --batch 64 --remat --profile prof/

The trace (XProf/TensorBoard and Perfetto files) goes to a directory per
benchmark row; the summary reads its Perfetto JSON and adds up the kernels that
ran on the accelerator (the stream lanes of each `/device:` process; on a CPU,
the host's XLA compute threads), per call and grouped by kind: attention
(cuDNN / flash kernels), matmul (GEMMs), layout (copies, transposes),
reduction, elementwise (XLA's loop fusions) and other. `device_busy_ms` beside
the step's wall time says how much of the step the device was working at all:
far below it means the step waits on the host (launches, transfers).
"""
from __future__ import annotations

import collections
import gzip
import json
from pathlib import Path
from typing import Any, Callable

# First match wins: attention kernels also contain "gemm"-like words, so they come first.
KINDS = (
    ("attention", ("cudnn", "fmha", "flash", "sdpa", "attention")),
    ("matmul", ("gemm", "cublas", "nvjet", "cutlass", "xmma", "wgmma", "matmul", "dot", "convolution")),
    ("layout", ("memcpy", "memset", "copy", "transpose", "concatenate", "dynamic-update-slice",
                "dynamic_update_slice", "pad")),
    ("reduction", ("reduce", "softmax", "norm")),
    ("elementwise", ("fusion", "loop", "elementwise", "convert", "multiply", "add")),
)
# Lanes of a device process that repeat the stream lanes' time at another level (modules, ops).
_DERIVED_LANES = ("xla modules", "xla ops", "steps", "tensorflow", "source", "launch stats")


def kernel_kind(name: str) -> str:
    """The KINDS group of a kernel name (case-insensitive substring rules), else "other"."""
    low = name.lower()
    for kind, words in KINDS:
        if any(w in low for w in words):
            return kind
    return "other"


def _lanes(trace: dict) -> tuple[dict, dict]:
    """{pid: process name}, {(pid, tid): thread name} from the trace's metadata events."""
    procs, threads = {}, {}
    for e in trace.get("traceEvents", []):
        if e.get("ph") != "M":
            continue
        if e.get("name") == "process_name":
            procs[e.get("pid")] = str(e.get("args", {}).get("name", ""))
        elif e.get("name") == "thread_name":
            threads[(e.get("pid"), e.get("tid"))] = str(e.get("args", {}).get("name", ""))
    return procs, threads


def device_events(trace: dict) -> tuple[list[tuple[str, float]], str]:
    """(kernel name, duration in us) of the work that ran on the device, and where it was read.

    A `/device:` process's stream lanes when there is one (its derived lanes, which
    repeat the same time per module or op, are skipped; a process with no lane named
    "Stream" keeps every lane but those); otherwise (a CPU run) the host's `tf_XLA`
    compute threads, less the runtime's own frames (names with "::") and end markers. Only the events
    that enclose no other on their lane count (`_leaves`).
    """
    procs, threads = _lanes(trace)
    dev = {p for p, n in procs.items() if "/device:" in n}
    keep: set = set()
    source = "device streams"
    for p in dev:
        lanes = {k: n.lower() for k, n in threads.items() if k[0] == p}
        streams = {k for k, n in lanes.items() if n.startswith("stream")}
        keep |= streams or {k for k, n in lanes.items() if not n.startswith(_DERIVED_LANES)}
    cpu = not keep
    if cpu:
        source = "host XLA threads"
        keep = {k for k, n in threads.items() if n.startswith("tf_XLA")}
    lanes: dict = collections.defaultdict(list)
    for e in trace.get("traceEvents", []):
        lane = (e.get("pid"), e.get("tid"))
        if e.get("ph") != "X" or lane not in keep:
            continue
        name = str(e.get("name", ""))
        if cpu and ("::" in name or name.startswith("end: ")):   # runtime frames and end markers
            continue
        lanes[lane].append((float(e.get("ts", 0.0)), float(e.get("dur", 0.0)), name))
    out = []
    for evs in lanes.values():
        out += [(name, d) for _, d, name in _leaves(evs)]
    return out, source


def _leaves(evs: list[tuple[float, float, str]]) -> list[tuple[float, float, str]]:
    """The events of one lane that enclose no other (a CPU `while` thunk encloses its body's
    kernels: counting both would count that time twice). evs: (start, duration, name)."""
    evs = sorted(evs, key=lambda e: (e[0], -e[1]))
    parent = [False] * len(evs)
    stack: list[int] = []
    for i, (ts, d, _) in enumerate(evs):
        while stack and evs[stack[-1]][0] + evs[stack[-1]][1] <= ts:
            stack.pop()
        if stack and ts + d <= evs[stack[-1]][0] + evs[stack[-1]][1]:
            parent[stack[-1]] = True
        stack.append(i)
    return [e for e, p in zip(evs, parent) if not p]


def summarize(events: list[tuple[str, float]], calls: int, top: int = 12) -> tuple[list[dict], list[dict]]:
    """Per-kind and top-kernel rows (ms per call, share of the device time, launches per call)."""
    if calls < 1:
        raise ValueError(f"calls: expected >= 1, got {calls}")
    total = sum(d for _, d in events) or 1.0
    by_kind: dict = collections.defaultdict(lambda: [0.0, 0])
    by_name: dict = collections.defaultdict(lambda: [0.0, 0])
    for name, d in events:
        for table, key in ((by_kind, kernel_kind(name)), (by_name, name)):
            table[key][0] += d
            table[key][1] += 1

    def rows(table, label, n=None):
        items = sorted(table.items(), key=lambda kv: -kv[1][0])[:n]
        return [{label: k, **({"kind": kernel_kind(k)} if label == "kernel" else {}),
                 "ms_per_call": v[0] / calls / 1e3, "share": v[0] / total, "launches_per_call": v[1] / calls}
                for k, v in items]
    return rows(by_kind, "kind"), rows(by_name, "kernel", top)


def read_trace(log_dir: str | Path) -> dict:
    """The newest Perfetto trace (`perfetto_trace.json.gz`) under a `jax.profiler.trace` directory."""
    found = sorted(Path(log_dir).rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"{log_dir}: no perfetto_trace.json.gz (was it written by jax.profiler.trace?)")
    with gzip.open(found[-1], "rt") as f:
        return json.load(f)


def profile_calls(fn: Callable[[], Any], calls: int, log_dir: str | Path, top: int = 12) -> dict:
    """Trace `calls` calls of `fn` (which blocks until its work is done) into log_dir and summarise them.

    -> {"device_busy_ms": device time per call, "source": where it was read, "kinds": [...],
    "kernels": [...]} (rows as `summarize`); nothing is timed here, the trace slows the calls.
    """
    import jax
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    with jax.profiler.trace(str(log_dir), create_perfetto_trace=True):
        for _ in range(calls):
            fn()
    events, source = device_events(read_trace(log_dir))
    kinds, kernels = summarize(events, calls, top)
    return {"device_busy_ms": sum(d for _, d in events) / calls / 1e3, "source": source,
            "kinds": kinds, "kernels": kernels}
