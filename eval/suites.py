"""Evaluation suites: `table2` (every baseline, ARMS, every ablation and the Oracle, one invocation)
and `long` (the same rows on >= 10-minute never-reset streams: retention and memory size over time).

    run_table2(out_dir, ckpt=RUN, episodes=150, rows=None, instructions=None, probe=None)
    run_long(out_dir, ckpt=RUN, minutes=10, ...)

Per row: Online rollouts of `episodes` per family (held-out paraphrases
unless `eval.split` says otherwise; a user template file with
`instructions`), the logs (`logs/<row>.jsonl`), the metrics, then
report.md / metrics.jsonl / plots (eval.report). Rows that differ only in
their switches (eval.baselines) run as one batched rollout over (row, family,
episode); their logs are what each row alone would give. The Probe protocol
(eval.probe) of chosen learned rows (default ARMS and Recognition→Controller)
goes beside the Online table ("Probe vs Online"). Without a checkpoint only the
Oracle row can run (it needs no trained model).
"""
from __future__ import annotations

import dataclasses
import re
import threading
import time
import warnings
from pathlib import Path
from typing import Callable, NamedTuple, Optional, Sequence

from arms_jax.plumbing.errors import CheckpointError, ConfigError, did_you_mean
from eval import baselines, online, report
from eval.diagnose import destination_counts, episode_verdicts, tally
from eval.metrics import summarize
from eval.rollout_log import append_jsonl_many, write_jsonl

SUITES = ("table2", "long")


def slug(name: str) -> str:
    """A file-name-safe form of a row name."""
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").lower() or "row"


def load_policy_params(ckpt: str | Path, policy) -> tuple[dict, list[str]]:
    """Policy params from a training run directory (RUN/checkpoints), a checkpoint root, or an
    `arms export --format safetensors` directory (model.safetensors: the weights alone, no optimizer).

    Returns (params, notes): the trained model tree, plus the policy's decision heads and
    action quantiles when the checkpoint holds them (else freshly initialised, said in notes).
    """
    import jax

    from arms_jax import checkpoint, export
    root = Path(ckpt)
    if (root / export.WEIGHTS).is_file():
        like = jax.eval_shape(policy.init_params, jax.random.PRNGKey(0))
        params, _ = export.load_safetensors(root, like=like)
        src = export.source_of(root)
        of = f" (step {src['step']} of {src.get('checkpoint')})" if src.get("step") is not None else ""
        return jax.tree.map(jax.numpy.asarray, params), [f"export {root / export.WEIGHTS}{of}"]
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
        seeds = sorted(d.name for d in p.glob("seed*") if d.is_dir()) if p.is_dir() else []
        hint = (f" (a run of `arms train --seeds`: evaluate one instance at a time, e.g. --ckpt {p / seeds[0]}; "
                f"instances: {', '.join(seeds)})" if seeds else "")
        raise CheckpointError(f"{ckpt}: expected a training run directory with config.json, found none{hint}")
    cfg = config_lib.load(cfg_file)
    return cfg if cli_cfg is None else dataclasses.replace(cfg, eval=cli_cfg.eval)


class _Setup(NamedTuple):
    ckpt: Optional[str]
    cfg: object
    ecfg: object
    rows: tuple
    env: object
    oracle_env: object
    comp: object
    ticks: int
    batch: int
    params: dict                # {"params": the checkpoint's policy params} once read (`_params`)
    notes: list
    row_ckpts: dict = {}        # {row: its own training run} (`arms eval --row-ckpt`), else the main one


def _setup(cfg, ckpt, episodes, rows, instructions, batch, ticks, families, skill_ticks=None,
           load_params: bool = True, row_ckpts: Optional[dict] = None) -> _Setup:
    """Rows (checked), envs, composer and the checkpoint's params of run config `cfg`, shared by every suite.

    load_params False: the checkpoint is not read (every learned row is read back from its logs).
    row_ckpts: {row: RUN} for rows with a model of their own (`arms train --row`)."""
    from sim_mjx.env import DualArmEnv

    ecfg = cfg.eval if episodes is None else dataclasses.replace(cfg.eval, episodes_per_family=episodes)
    rows = tuple(rows) if rows else (baselines.TABLE2_ROWS if ckpt else (baselines.ORACLE,))
    for r in rows:
        if r not in baselines.ALL_ROWS:
            raise ConfigError(f"--rows: expected names from {', '.join(baselines.ALL_ROWS)}, got {r!r}"
                              + did_you_mean(r, baselines.ALL_ROWS))
    row_ckpts = dict(row_ckpts or {})
    for r, run in row_ckpts.items():
        baselines.check_trainable(r, "--row-ckpt")
        if r not in rows:
            raise ConfigError(f"--row-ckpt: row {r!r} has a checkpoint but is not among the rows run "
                              f"({', '.join(rows)})")
        _run_config(run)                                # a clear error now for a run without config.json
    learned = [r for r in rows if r != baselines.ORACLE]
    # every module forced: no weights are read; a row forcing one module reads the rest from a checkpoint
    trained = [r for r in learned if r != baselines.ORACLE_DECISIONS and r not in row_ckpts]
    if trained and ckpt is None:
        raise ConfigError(f"--ckpt: rows {', '.join(trained)} need a trained run; only the Oracle and "
                          f"{baselines.ORACLE_DECISIONS} run without one")
    sim = dataclasses.replace(cfg.sim, num_slots=max(cfg.sim.num_slots, 8), camera=bool(learned) or cfg.sim.camera)
    env = DualArmEnv(sim)
    # the oracle reads the world, not the camera: its row skips rendering (same scene, same physics)
    oracle_env = DualArmEnv(dataclasses.replace(sim, camera=cfg.sim.camera), scene=env.scene) \
        if sim.camera != cfg.sim.camera else env
    T = ticks or cfg.stream.ticks
    comp = online.composer_for(env, T, ecfg.split, instructions, skill_ticks or cfg.stream.skill_ticks)
    B = batch or min(sim.num_envs, ecfg.episodes_per_family * len(families))
    st = _Setup(ckpt, cfg, ecfg, rows, env, oracle_env, comp, T, B, {}, [], row_ckpts)
    if learned and load_params:
        if any(r not in row_ckpts for r in learned):
            _params(st)
        for r in row_ckpts:
            _row_model(st, r)
    return st


def _params(st: _Setup):
    """The checkpoint's policy params, read on first use (a resumed suite may need none). Without a
    checkpoint (diagnostic rows only, every module output forced) freshly initialised ones."""
    if "params" not in st.params:
        import jax

        from arms_jax.policy import Policy
        policy = Policy(st.cfg.policy, st.cfg.model, st.env.scene.num_slots, st.env.scene)
        if st.ckpt is None:
            st.params["params"] = policy.init_params(jax.random.PRNGKey(0))
            st.notes.append("no checkpoint: freshly initialised weights (every module output is forced)")
        else:
            st.params["params"], notes = load_policy_params(st.ckpt, policy)
            st.notes.extend(notes)
    return st.params["params"]


def _row_model(st: _Setup, row: str):
    """(policy config, model config, params) of a row with its own run (`row_ckpts`), read on first use."""
    key = ("row", row)
    if key not in st.params:
        from arms_jax.policy import Policy
        run = st.row_ckpts[row]
        rcfg = _run_config(run)
        policy = Policy(baselines.row_config(row, rcfg.policy), rcfg.model, st.env.scene.num_slots, st.env.scene)
        params, notes = load_policy_params(run, policy)
        how = ("trained as the row" if baselines.trained_as(row, rcfg.policy)
               else "another run's weights with the row's switches")
        st.notes.append(f"{row}: its own run {run}, {how}; " + "; ".join(notes))
        st.params[key] = (rcfg.policy, rcfg.model, params)
    return st.params[key]


def _row_weights(st: _Setup, row: str):
    """(base policy config, model config, params) a learned row runs on: its own run's (`row_ckpts`),
    else the main checkpoint's."""
    return _row_model(st, row) if row in st.row_ckpts else (st.cfg.policy, st.cfg.model, _params(st))


def _agent(st: _Setup, row: str, instructions: Optional[str]):
    base, model, params = ((st.cfg.policy, st.cfg.model, None) if row == baselines.ORACLE
                           else _row_weights(st, row))
    return baselines.make_agent(row, _policy_cls(row), base, model, params, st.env.scene,
                                st.ecfg.split, instructions)


def _plan_order(families: Sequence[str], episodes: int) -> dict[tuple[str, int], int]:
    """(family letter, episode index) -> position in the plan (family-major), as a row's log is written."""
    return {(f, i): k for k, (f, i) in enumerate((f, i) for f in families for i in range(episodes))}


def _complete_stats(out: Path, row: str, logs: list, families: Sequence[str], episodes: int) -> Optional[dict]:
    """The saved run statistics of `row` (logs/<row>.stats.json, else just its episode count) when its
    planned `logs` are all there, else None (the row must run). `episodes` is always the logs' count:
    a run cut after its last batch's logs were appended but before it saved its statistics leaves
    those of an earlier, shorter run, and then `stats_over_episodes` says how many episodes its
    throughput, wall time and NaN / contact counts cover."""
    import json
    if len(logs) != len(families) * episodes:
        return None
    stats_path = out / "logs" / f"{slug(row)}.stats.json"
    saved = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    if saved.get("episodes", len(logs)) != len(logs):
        saved["stats_over_episodes"] = saved["episodes"]
    return {**saved, "episodes": len(logs)}


def planned_logs(out: Path, row: str, families: Sequence[str], episodes: int, ticks: int) -> list:
    """The logs of `row` in out/logs that belong to the plan (families x indices 0..episodes-1, `ticks`
    long), in plan order; [] without a file. Others are set aside with a warning, and so is a torn
    last line (a run killed while appending a batch)."""
    from eval.rollout_log import read_jsonl
    path = out / "logs" / f"{slug(row)}.jsonl"
    if not path.exists():
        return []
    logs = read_jsonl(path, torn_tail_ok=True)
    order = _plan_order(families, episodes)
    keep = {}
    for log in logs:
        key = (log.family, log.spec.episode)
        if key in order and key not in keep and log.arm_distance.shape[0] == ticks:
            keep[key] = log
    if len(keep) != len(logs):
        warnings.warn(f"{path}: holds other episodes than planned ({len(logs)} logs, {len(keep)} of them planned; "
                      f"want families {''.join(families)} x {episodes} of {ticks} ticks); the others are set "
                      f"aside and the missing episodes run", RuntimeWarning)
    return [keep[k] for k in sorted(keep, key=order.get)]


def reusable_logs(out: Path, row: str, families: Sequence[str], episodes: int, ticks: int
                  ) -> Optional[tuple[list, dict]]:
    """(logs, run statistics) of `row` already in out/logs when they are exactly the planned
    episodes (`planned_logs` holds all of them and nothing else), else None (the row must run)."""
    logs = planned_logs(out, row, families, episodes, ticks)
    stats = _complete_stats(out, row, logs, families, episodes)
    return None if stats is None else (logs, stats)


def _evaluate_rows(st: _Setup, out: Path, families: Sequence[str], instructions: Optional[str],
                   keep_records: Sequence[str] = (), resume: bool = False) -> tuple[dict, dict, dict, dict]:
    """Every row of `st`: Online rollouts -> logs/<row>.jsonl (+ .stats.json), metrics, failure table.

    Rows that share one program (`online.same_program`: Table 2's switchable rows, built from one
    canonical config with their switches as per-env data) run as ONE rollout (`online.evaluate_rows`,
    batch `st.batch` over their (row, family, episode) triples; Recognition→Controller is one of them);
    the Oracle, the oracle-decisions row and a row of another memory capacity run apart. Each row's logs equal
    its own run's; its stats' episodes_per_s and wall_s are the shared rollout's (rollout_rows > 1,
    rollout_group names the rows). resume: a row keeps the planned episodes its log holds
    (`planned_logs`): all of them are read back, not rerun; otherwise only the missing ones run, so
    an interrupted suite continues where it stopped. Returns (results, extra run statistics, failures, {row: {record: [E, T] array}} for the
    per-tick readouts named in `keep_records` that the row's agent records; rows read back keep none).
    """
    import jax

    from arms_jax.plumbing.rundir import atomic_write_json
    (out / "logs").mkdir(parents=True, exist_ok=True)
    extra, kept, row_logs, have = {}, {}, {}, {}
    todo = []
    E = st.ecfg.episodes_per_family
    for r in st.rows:
        # a resumed row keeps the planned episodes it has: all of them -> read back, else the others run
        got = planned_logs(out, r, families, E, st.ticks) if resume else []
        stats = _complete_stats(out, r, got, families, E) if got else None
        if stats is not None:
            row_logs[r] = got
            extra[r] = {**stats, "read_back": True}
        else:
            todo.append(r)
            have[r] = got
    agents = [_agent(st, r, instructions) for r in todo]
    # the Oracle row runs on its own env (no camera): never in a learned row's group
    envs = [st.oracle_env if r == baselines.ORACLE else st.env for r in todo]
    groups = [[todo[i] for i in g] for g in online.group_agents(agents)]
    by_row = dict(zip(todo, zip(agents, envs)))

    def group_args(group):      # what a group's rollout runs on: shared by its compile-ahead job
        assert all(by_row[r][1] is by_row[group[0]][1] for r in group)
        # a group smaller than --batch (e.g. a row with its own weights, alone) is not padded up to it;
        # the size counts the whole plan, so a resumed group keeps the batch of its first run
        return dict(env=by_row[group[0]][1], agents=[by_row[r][0] for r in group], comp=st.comp, cfg=st.ecfg,
                    ticks=st.ticks, batch=min(st.batch, len(group) * E * len(families)), families=families,
                    skip=[{(lg.family, lg.spec.episode) for lg in have[r]} for r in group])
    ahead = None
    if len(groups) > 1 and st.ecfg.compile_ahead:
        ahead = _compile_ahead([(" + ".join(g), lambda g=g: online.compile_rows(**group_args(g)))
                                for g in groups[1:]])
    for gi, group in enumerate(groups):
        if gi == 1 and ahead is not None:
            ahead.join()        # the later groups' programs are compiled (or being compiled: wait for them)
        args = group_args(group)
        group_agents = args["agents"]
        # a row kept by a resume keeps no per-tick records: its old episodes' runs are gone
        want = [k for k in keep_records if k in group_agents[0].record and not any(have[r] for r in group)]
        paths = [out / "logs" / f"{slug(r)}.jsonl" for r in group]
        for r, path in zip(group, paths):   # the file holds exactly what is kept from here on
            write_jsonl(path, have[r])

        def keep(done, paths=paths):
            append_jsonl_many({paths[i]: [lg for j, lg in done if j == i] for i in {j for j, _ in done}})

        t0 = time.perf_counter()
        logs_r, stats_r = online.evaluate_rows(**args, keep_runs=bool(want), on_batch=keep)
        wall = time.perf_counter() - t0
        order = _plan_order(families, E)
        for r, path, logs, stats in zip(group, paths, logs_r, stats_r):
            logs = sorted(have[r] + logs, key=lambda lg: order[(lg.family, lg.spec.episode)])
            write_jsonl(path, logs)          # in plan order, as a run without a resume writes it
            extra[r] = {"episodes": len(logs), "batch": args["batch"], "episodes_per_s": stats["episodes_per_s"],
                        **({"resumed_with": len(have[r])} if have[r] else {}),
                        "wall_s": wall, "nan_resets": stats["nan_resets"],
                        "contact_full_ticks": stats["contact_full_ticks"], "device": str(jax.devices()[0]),
                        "rollout_rows": stats["rollout_rows"],
                        **({"rollout_group": " + ".join(group[i] for i in stats["rollout_agents"]),
                            "model_blocks": stats["model_blocks"]} if stats["rollout_rows"] > 1 else {})}
            atomic_write_json(out / "logs" / f"{slug(r)}.stats.json", extra[r])
            if want:
                kept[r] = {k: stats["records"][k] for k in want}
            row_logs[r] = logs
    results, failures = {}, {}
    for r in st.rows:
        verdicts = episode_verdicts(row_logs[r], st.ecfg)
        results[r] = {**summarize(row_logs[r], st.ecfg), "destinations": destination_counts(row_logs[r]),
                      "verdicts": verdicts}
        failures[r] = tally(verdicts)
    extra = {r: extra[r] for r in st.rows}
    return results, extra, failures, kept


def _compile_ahead(jobs: Sequence[tuple[str, Callable[[], int]]]) -> threading.Thread:
    """Run the (name, compile job) pairs in order on one host thread, started here. XLA compiles
    without the GIL, so a group's programs compile while the device runs the group before it; a job
    that fails is a warning, and its group then compiles when it runs."""
    def work():
        for name, job in jobs:
            try:
                job()
            except Exception as e:  # the group's own run raises it where it matters
                warnings.warn(f"eval.compile_ahead: compiling {name} ahead failed ({type(e).__name__}: {e}); "
                              "it compiles when it runs", RuntimeWarning)
    thread = threading.Thread(target=work, name="arms-compile-ahead", daemon=True)
    thread.start()
    return thread


def _meta(st: _Setup, ckpt: Optional[str], instructions: Optional[str]) -> dict:
    import jax
    meta = {"checkpoint": ckpt or "none (Oracle only)", "episodes per family": st.ecfg.episodes_per_family,
            "ticks per episode": st.ticks, "split": st.ecfg.split,
            "instructions": instructions or "package templates", "seed": st.ecfg.seed,
            **({"notes": "; ".join(st.notes)} if st.notes else {})}
    meta["device"] = str(jax.devices()[0])
    return meta


class RowResults(NamedTuple):
    """What `evaluate_rows` measured: per row metrics, run statistics and failure tables."""
    setup: _Setup
    results: dict
    extra: dict
    failures: dict


def evaluate_rows(out_dir: str | Path, *, ckpt: Optional[str] = None, episodes: Optional[int] = None,
                  rows: Optional[Sequence[str]] = None, instructions: Optional[str] = None,
                  batch: Optional[int] = None, ticks: Optional[int] = None,
                  families: Sequence[str] = ("A", "B", "C", "D"), cli_cfg=None, resume: bool = False,
                  row_ckpts: Optional[dict] = None) -> RowResults:
    """The rows' Online evaluation (logs under out_dir/logs) without the report: independent rows
    can run apart (the demo runs the Oracle row while it trains) and `write_table2` joins them.
    resume: rows whose logs are complete are read back (`_evaluate_rows`)."""
    st = _setup(_run_config(ckpt, cli_cfg), ckpt, episodes, rows, instructions, batch, ticks, families,
                load_params=not resume, row_ckpts=row_ckpts)
    results, extra, failures, _ = _evaluate_rows(st, Path(out_dir), families, instructions, resume=resume)
    return RowResults(st, results, extra, failures)


def default_probe_rows(rows: Sequence[str]) -> tuple[str, ...]:
    """The rows probed unless told otherwise: ARMS and Recognition→Controller (the paper's Probe/Online
    pair: the same front-end, acting with and without the rest of the policy), where requested."""
    return tuple(r for r in (baselines.ARMS, baselines.RECOGNITION_CONTROLLER) if r in rows)


def check_probe_rows(rows: Sequence[str]) -> None:
    """A clear error for names that are not learned rows of Table 2 (the Oracle acts by itself)."""
    bad = [r for r in rows if r not in baselines.TABLE2_ROWS or r == baselines.ORACLE]
    if bad:
        learned = [r for r in baselines.TABLE2_ROWS if r != baselines.ORACLE]
        raise ConfigError(f"--probe-rows: expected learned rows of Table 2 ({', '.join(learned)}), got "
                          f"{', '.join(map(repr, bad))}" + did_you_mean(bad[0], learned))


def probe_rows(st: _Setup, out: Path, rows: Sequence[str], families: Sequence[str],
               instructions: Optional[str] = None, resume: bool = False) -> dict[str, dict]:
    """The Probe protocol (eval.probe.run_probe: the oracle acts, the row's policy perceives) of each
    learned row in `rows` on the Online plan's episodes -> {row: probe scores}; each row's scores go to
    out/logs/<row>.probe.json and, with `resume`, are read back when they cover the same episodes."""
    import json

    from arms_jax.plumbing.rundir import atomic_write_json
    from arms_jax.policy import Policy
    from eval import probe
    check_probe_rows(rows)
    want = {"episodes": st.ecfg.episodes_per_family * len(families), "families": "".join(families),
            "ticks": st.ticks}
    scores = {}
    for r in rows:
        path = out / "logs" / f"{slug(r)}.probe.json"
        if resume and path.exists():
            old = json.loads(path.read_text())
            if all(old.get(k) == v for k, v in want.items()):
                scores[r] = old
                continue
        base, model, params = _row_weights(st, r)
        policy = Policy(baselines.row_config(r, base), model, st.env.scene.num_slots, st.env.scene)
        got = probe.run_probe(st.env, policy, params, st.comp, st.ecfg, ticks=st.ticks, batch=st.batch,
                              families=tuple(families), instructions_path=instructions)
        scores[r] = {**got, **want}
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, scores[r])
    return scores


def write_table2(out_dir: str | Path, parts: Sequence[RowResults], *, ckpt: Optional[str] = None,
                 instructions: Optional[str] = None, families: Sequence[str] = ("A", "B", "C", "D"),
                 video: bool = True, probe: Optional[dict] = None) -> Path:
    """report.md etc. of the rows in `parts` (in order), with the Probe scores `probe` ({row: scores})
    beside them; meta and videos from the first part."""
    first = parts[0]
    st = first.setup
    merged = [{k: v for p in parts for k, v in getattr(p, f).items()} for f in ("results", "extra", "failures")]
    out = Path(out_dir)
    vids = []
    if video:
        from eval import video as video_lib
        vid_row = baselines.ARMS if baselines.ARMS in st.rows else st.rows[0]
        vids = video_lib.family_videos(out, st.env, st.comp, st.ecfg, results_row=vid_row,
                                       agent=_agent(st, vid_row, instructions), ticks=st.ticks, families=families)
    return report.write_report(out, merged[0], probe=probe, meta=_meta(st, ckpt, instructions), extra=merged[1],
                               videos=vids, failures=merged[2])


def run_table2(out_dir: str | Path, *, ckpt: Optional[str] = None, episodes: Optional[int] = None,
               rows: Optional[Sequence[str]] = None, instructions: Optional[str] = None,
               batch: Optional[int] = None, ticks: Optional[int] = None, families: Sequence[str] = ("A", "B", "C", "D"),
               video: bool = True, cli_cfg=None, resume: bool = False,
               probe: Optional[Sequence[str]] = None, row_ckpts: Optional[dict] = None) -> Path:
    """Evaluate every requested row of Table 2 and write the report into `out_dir`; returns report.md.
    resume: rows already complete in out_dir/logs are read back instead of rerun. probe: the rows
    whose Probe readouts the report sets beside their Online scores (default `default_probe_rows`;
    () for none). row_ckpts: {row: RUN} for rows with a model of their own (`arms train --row`)."""
    if probe:
        check_probe_rows(probe)                         # before the rollouts, not after them
    part = evaluate_rows(out_dir, ckpt=ckpt, episodes=episodes, rows=rows, instructions=instructions, batch=batch,
                         ticks=ticks, families=families, cli_cfg=cli_cfg, resume=resume, row_ckpts=row_ckpts)
    which = default_probe_rows(part.setup.rows) if probe is None else tuple(probe)
    scores = probe_rows(part.setup, Path(out_dir), which, families, instructions, resume) if which else None
    return write_table2(out_dir, [part], ckpt=ckpt, instructions=instructions, families=families, video=video,
                        probe=scores)


def run_long(out_dir: str | Path, *, ckpt: Optional[str] = None, episodes: Optional[int] = None,
             rows: Optional[Sequence[str]] = None, instructions: Optional[str] = None,
             batch: Optional[int] = None, minutes: float = 10.0, ticks: Optional[int] = None,
             families: Sequence[str] = ("A", "B", "C", "D"), cli_cfg=None) -> Path:
    """The long-stream suite (Table 3's last row): never-reset streams of `minutes` (>= 10 by default).

    Each family's five skills are spread over the whole stream (stream.skill_ticks = ticks / 5), so a
    guard set at the start fires minutes later and a recall asks about actions taken minutes before.
    Retention = EAS on these streams; the memory's entries are recorded every tick to show they
    stay bounded. Writes long.md, long_metrics.jsonl, memory_over_time.png and logs/.
    """
    cfg = _run_config(ckpt, cli_cfg)
    T = ticks or int(round(minutes * 60.0 / cfg.sim.ctrl_dt))
    if T < cfg.stream.ticks:  # spreading the skills thinner than the standard streams is the point
        raise ConfigError(f"--minutes: a long stream must be at least stream.ticks = {cfg.stream.ticks} ticks "
                          f"({cfg.stream.ticks * cfg.sim.ctrl_dt / 60.0:.2f} min), got {T} ticks")
    st = _setup(cfg, ckpt, episodes, rows, instructions, batch, T, families, skill_ticks=max(1, T // 5))
    out = Path(out_dir)
    results, extra, failures, kept = _evaluate_rows(st, out, families, instructions,
                                                    keep_records=("memory_valid",))
    cap = int(st.cfg.policy.memory_capacity)
    meta = {**_meta(st, ckpt, instructions), "stream minutes": round(T * st.env.cfg.ctrl_dt / 60.0, 2),
            "skill_ticks": st.comp.skill_ticks, "memory capacity": cap}
    return report.write_long_report(out, results, kept, meta=meta, extra=extra, failures=failures,
                                    ctrl_dt=st.env.cfg.ctrl_dt)


def _policy_cls(row: str):
    if row == baselines.ORACLE:
        return None
    from arms_jax.policy import Policy
    return Policy
