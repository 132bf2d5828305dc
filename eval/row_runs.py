"""Which training run holds which Table 2 row's model: `arms train --rows` writes it, `arms eval` reads it.

    plan = row_runs.plan(["ARMS", "MemoryVLA", "Recognition→Controller", ...], cfg.policy)
    # {model name: (PolicyConfig it trains with, rows it serves)}
    row_runs.write(RUNS, plan)              # RUNS/rows.json
    ckpt, row_ckpts = row_runs.resolve(RUNS, rows)   # for suites.run_table2

Rows whose models would train identically share one: a row's training config is
its PolicyConfig with the control-scheme fields (`baselines.INFERENCE_ONLY`:
hard interrupt, backbone stride) at their defaults, so Fixed-rate VLA and
Recognition→Controller (no memory, no embodied-state segment) share a model, as
do SwitchVLA and w/o memory module, and the hard-interrupt ablation uses ARMS's.
Each model's run keeps that training config; the evaluation applies the row's own
fields on top (`baselines.row_config`), as for any `--row-ckpt`.

RUNS/rows.json::

    {"rows": {row: model name}, "models": {model name: [rows]}}

with one ordinary run directory RUNS/<model name> per model (train/loop.py).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Sequence

from arms_jax.plumbing.errors import CheckpointError, ConfigError
from arms_jax.plumbing.rundir import atomic_write_json
from arms_jax.policy_config import PolicyConfig
from eval import baselines

ROWS_FILE = "rows.json"
# `arms train --rows` shorthands: the paper's trained rows, and every learned row of the table
ROW_SETS = {"paper": tuple(baselines.BASELINES) + (baselines.RECOGNITION_CONTROLLER, baselines.ARMS),
            "all": baselines.TRAINABLE_ROWS}


def parse_rows(text: str) -> tuple[str, ...]:
    """`--rows` of `arms train`: a set name (ROW_SETS) or comma-separated row names (checked)."""
    if text.strip() in ROW_SETS:
        return ROW_SETS[text.strip()]
    rows = tuple(dict.fromkeys(r.strip() for r in text.split(",") if r.strip()))
    if not rows:
        raise ConfigError(f"--rows: expected {' or '.join(ROW_SETS)} or comma-separated row names, got {text!r}")
    for r in rows:
        baselines.check_trainable(r, "--rows")
    return rows


def plan(rows: Sequence[str], base: PolicyConfig) -> dict[str, tuple[PolicyConfig, tuple[str, ...]]]:
    """{model name: (training PolicyConfig, the rows it serves)}, one model per distinct training config
    of `rows`, named by the slug of its first row (ARMS's model is named "arms")."""
    from eval.suites import slug
    by_cfg: dict[PolicyConfig, list[str]] = {}
    for r in rows:
        baselines.check_trainable(r, "--rows")
        by_cfg.setdefault(baselines.training_config(baselines.row_config(r, base)), []).append(r)
    out = {}
    for pc, served in by_cfg.items():
        lead = baselines.ARMS if baselines.ARMS in served else served[0]
        out[slug(lead)] = (pc, tuple(served))
    return out


def write(root: str | Path, models: dict[str, tuple[PolicyConfig, tuple[str, ...]]]) -> Path:
    """RUNS/rows.json for a `plan` (atomic)."""
    path = Path(root) / ROWS_FILE
    Path(root).mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, {"rows": {r: name for name, (_, rs) in models.items() for r in rs},
                             "models": {name: list(rs) for name, (_, rs) in models.items()}})
    return path


def read(root: str | Path) -> Optional[dict[str, Path]]:
    """{row: its model's run directory} from RUNS/rows.json, or None when `root` has none."""
    path = Path(root) / ROWS_FILE
    if not path.exists():
        return None
    try:
        rows = json.loads(path.read_text())["rows"]
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: expected {{\"rows\": {{row: model}}, ...}} as `arms train --rows` "
                              f"writes ({e})") from None
    out = {}
    for row, name in rows.items():
        run = Path(root) / str(name)
        if not (run / "config.json").exists():
            raise CheckpointError(f"{path}: row {row!r} names run {run}, which has no config.json")
        out[row] = run
    return out


def resolve(root: str | Path, rows: Optional[Sequence[str]]) -> tuple[Optional[str], dict[str, str]]:
    """(main checkpoint, {row: run}) for `arms eval --ckpt RUNS` on a `--rows` training folder: ARMS's
    model is the main one (rows without a model of their own switch it); every other row among `rows`
    (default: all of Table 2) with a model of its own gets it."""
    runs = read(root)
    if runs is None:
        raise CheckpointError(f"{root}: expected {ROWS_FILE} (a folder from `arms train --rows`)")
    wanted = tuple(rows) if rows else baselines.TABLE2_ROWS
    main = runs.get(baselines.ARMS)
    own = {r: str(runs[r]) for r in wanted if r in runs and r != baselines.ARMS and runs[r] != main}
    return (None if main is None else str(main)), own
