"""Evaluation suites: `table2` (every baseline, ARMS, every ablation and the Oracle, one invocation).

    run_table2(out_dir, ckpt=RUN, episodes=150, rows=None, instructions=None)

Per row: Online rollouts of `episodes` per family (held-out paraphrases
unless `eval.split` says otherwise; a user template file with
`instructions`), the logs (`logs/<row>.jsonl`), the metrics, then
report.md / metrics.jsonl / plots (eval.report). Without a checkpoint only the
Oracle row can run (it needs no trained model).
"""
from __future__ import annotations

import dataclasses
import re
import time
from pathlib import Path
from typing import Optional, Sequence

from arms_jax.plumbing.errors import CheckpointError, ConfigError, did_you_mean
from eval import baselines, online, report
from eval.diagnose import failure_table
from eval.metrics import summarize
from eval.rollout_log import write_jsonl

SUITES = ("table2",)


def slug(name: str) -> str:
    """A file-name-safe form of a row name."""
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").lower() or "row"


def load_policy_params(ckpt: str | Path, policy) -> tuple[dict, list[str]]:
    """Policy params from a training run directory (RUN/checkpoints) or a checkpoint root.

    Returns (params, notes): the trained model tree, plus the policy's decision heads and
    action quantiles when the checkpoint holds them (else freshly initialised, said in notes).
    """
    import jax

    from arms_jax import checkpoint
    root = Path(ckpt)
    if (root / "checkpoints").is_dir():
        root = root / "checkpoints"
    ck = checkpoint.restore(root)
    tree = ck.trees.get("state", ck.trees)
    saved = tree.get("params", tree) if isinstance(tree, dict) else tree
    fresh = policy.init_params(jax.random.PRNGKey(0))
    notes = [f"checkpoint {ck.path} (step {ck.step})"]
    if isinstance(saved, dict) and "model" in saved:
        params = {**fresh, **saved}
        missing = sorted(set(fresh) - set(saved))
    else:
        params = {**fresh, "model": saved}
        missing = sorted(set(fresh) - {"model"})
    if missing:
        notes.append(f"not in the checkpoint, freshly initialised: {', '.join(missing)}")
    return params, notes


def _run_config(ckpt: Optional[str], cli_cfg=None):
    """The run's config (from RUN/config.json; its eval section from the command line if given)."""
    from arms_jax import config as config_lib
    if ckpt is None:
        return cli_cfg if cli_cfg is not None else config_lib.preset("tiny")
    p = Path(ckpt)
    cfg_file = p / "config.json" if (p / "config.json").exists() else p.parent / "config.json"
    if not cfg_file.exists():
        raise CheckpointError(f"{ckpt}: expected a training run directory with config.json, found none")
    cfg = config_lib.load(cfg_file)
    return cfg if cli_cfg is None else dataclasses.replace(cfg, eval=cli_cfg.eval)


def run_table2(out_dir: str | Path, *, ckpt: Optional[str] = None, episodes: Optional[int] = None,
               rows: Optional[Sequence[str]] = None, instructions: Optional[str] = None,
               batch: Optional[int] = None, ticks: Optional[int] = None, families: Sequence[str] = ("A", "B", "C", "D"),
               video: bool = True, cli_cfg=None) -> Path:
    """Evaluate every requested row of Table 2 and write the report into `out_dir`; returns report.md."""
    from sim_mjx.env import DualArmEnv

    cfg = _run_config(ckpt, cli_cfg)
    ecfg = cfg.eval if episodes is None else dataclasses.replace(cfg.eval, episodes_per_family=episodes)
    rows = tuple(rows) if rows else (baselines.TABLE2_ROWS if ckpt else (baselines.ORACLE,))
    for r in rows:
        if r not in baselines.TABLE2_ROWS:
            raise ConfigError(f"--rows: expected names from {', '.join(baselines.TABLE2_ROWS)}, got {r!r}"
                              + did_you_mean(r, baselines.TABLE2_ROWS))
    learned = [r for r in rows if r != baselines.ORACLE]
    if learned and ckpt is None:
        raise ConfigError(f"--ckpt: rows {', '.join(learned)} need a trained run; only the Oracle runs without one")
    sim = dataclasses.replace(cfg.sim, num_slots=max(cfg.sim.num_slots, 8), camera=bool(learned) or cfg.sim.camera)
    env = DualArmEnv(sim)
    # the oracle reads the world, not the camera: its row skips rendering (same scene, same physics)
    oracle_env = DualArmEnv(dataclasses.replace(sim, camera=cfg.sim.camera), scene=env.scene) \
        if sim.camera != cfg.sim.camera else env
    T = ticks or cfg.stream.ticks
    comp = online.composer_for(env, T, ecfg.split, instructions, cfg.stream.skill_ticks)
    B = batch or min(sim.num_envs, ecfg.episodes_per_family * len(families))
    out = Path(out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)

    params, notes = None, []
    if learned:
        from arms_jax.policy import Policy
        probe_policy = Policy(cfg.policy, cfg.model, env.scene.num_slots, env.scene)
        params, notes = load_policy_params(ckpt, probe_policy)

    results, extra, failures = {}, {}, {}
    for r in rows:
        if r == baselines.ORACLE:
            agent = baselines.make_agent(r, None, cfg.policy, cfg.model, None, env.scene)
        else:
            from arms_jax.policy import Policy
            agent = baselines.make_agent(r, Policy, cfg.policy, cfg.model, params, env.scene, ecfg.split,
                                         instructions)
        t0 = time.perf_counter()
        row_env = oracle_env if r == baselines.ORACLE else env
        logs, stats = online.evaluate(row_env, agent, comp, ecfg, ticks=T, batch=B, families=families)
        write_jsonl(out / "logs" / f"{slug(r)}.jsonl", logs)
        results[r] = summarize(logs, ecfg)
        failures[r] = failure_table(logs, ecfg)
        extra[r] = {"episodes": stats["episodes"], "episodes_per_s": stats["episodes_per_s"],
                    "wall_s": time.perf_counter() - t0, "nan_resets": stats["nan_resets"]}
    meta = {"checkpoint": ckpt or "none (Oracle only)", "episodes per family": ecfg.episodes_per_family,
            "ticks per episode": T, "split": ecfg.split, "instructions": instructions or "package templates",
            "seed": ecfg.seed, **({"notes": "; ".join(notes)} if notes else {})}
    import jax
    meta["device"] = str(jax.devices()[0])
    vids = []
    if video:
        from eval import video as video_lib
        vid_row = baselines.ARMS if baselines.ARMS in rows else rows[0]
        vids = video_lib.family_videos(out, env, comp, ecfg, results_row=vid_row,
                                       agent=(baselines.make_agent(vid_row, _policy_cls(vid_row), cfg.policy,
                                                                   cfg.model, params, env.scene, ecfg.split,
                                                                   instructions)),
                                       ticks=T, families=families)
    return report.write_report(out, results, meta=meta, extra=extra, videos=vids, failures=failures)


def _policy_cls(row: str):
    if row == baselines.ORACLE:
        return None
    from arms_jax.policy import Policy
    return Policy
