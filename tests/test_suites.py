"""Evaluation suites end to end (the long-stream suite; table2 runs in the demo and CLI tests)."""
from __future__ import annotations

import dataclasses
import json

import pytest

from arms_jax import config as config_lib
from arms_jax.plumbing.errors import ConfigError
from eval import suites


@pytest.mark.slow
def test_long_suite_spreads_events_over_the_stream_and_reports_retention(tmp_path):
    """Oracle only, family A, the shortest stream the expert's skills fit (5 x 225 ticks): the
    composer spaces the family's skills over the whole stream and long.md reports retention = EAS."""
    cfg = config_lib.override(config_lib.preset("tiny"), {"sim.num_envs": "1", "eval.episodes_per_family": "1",
                                                          "stream.ticks": "1125", "stream.skill_ticks": "225"})
    path = suites.run_long(tmp_path, minutes=0.375, families=("A",), cli_cfg=cfg)   # 1125 ticks
    text = path.read_text()
    assert "stream minutes: 0.38" in text and "skill_ticks: 225" in text
    recs = [json.loads(line) for line in (tmp_path / "long_metrics.jsonl").read_text().splitlines()]
    over = next(r for r in recs if r["family"] == "overall")
    assert over["row"] == "Oracle / Human" and over["retention"] == over["EAS"]
    assert (tmp_path / "logs" / "oracle_human.jsonl").exists()


def test_long_suite_rejects_a_stream_shorter_than_the_standard_one(tmp_path):
    """--minutes below stream.ticks is a config error naming the flag, before anything is built."""
    cfg = config_lib.preset("tiny")
    with pytest.raises(ConfigError, match="--minutes: a long stream must be at least stream.ticks = 1300"):
        suites.run_long(tmp_path, minutes=0.2, cli_cfg=cfg)


def test_table2_resume_reads_complete_rows_back_instead_of_running_them(tmp_path):
    """Logs already holding exactly the planned episodes are read back (no rollout, no checkpoint
    read); a log file with other episodes is refused with a warning (the row would run again)."""
    from eval.rollout_log import ForegroundTask, write_jsonl
    from rollout_scenes import BOX, LEFT, Scene

    fg = ForegroundTask(((1, BOX),), 0)
    logs = [Scene(1000).stow(LEFT, 1, 50, 150, BOX, 152).move_arm(LEFT, 40, 160).log("A", foreground=fg, episode=i)
            for i in range(2)]
    (tmp_path / "logs").mkdir()
    write_jsonl(tmp_path / "logs" / "oracle_human.jsonl", logs)
    cfg = config_lib.override(config_lib.preset("tiny"), {"stream.skill_ticks": "200"})
    path = suites.run_table2(tmp_path, episodes=2, families=("A",), ticks=1000, video=False, cli_cfg=cfg,
                             resume=True)
    text = path.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| Oracle / Human |"))
    assert row.rstrip().endswith("| 100.0 |") and "read_back" in text          # EAS 100, from the logs
    assert suites.reusable_logs(tmp_path, suites.baselines.ORACLE, ("A",), 3, 1000) is None   # one missing
    with pytest.warns(RuntimeWarning, match="holds other episodes"):
        assert suites.reusable_logs(tmp_path, suites.baselines.ORACLE, ("A",), 2, 1300) is None
    assert suites.reusable_logs(tmp_path, "ARMS", ("A",), 2, 1000) is None          # no file: the row runs


def test_an_interrupted_row_resumes_with_the_episodes_it_kept(tmp_path, monkeypatch):
    """Each batch's logs reach the row's file before the next batch runs; a run killed after its first
    batch (and a torn line appended after it) resumes running only the missing episodes, and ends with
    the file an uninterrupted run writes. The rollout is a stand-in giving each (family, episode) its
    own hand-built log, so only the suite's bookkeeping is under test."""
    from eval import online
    from eval.rollout_log import ForegroundTask
    from rollout_scenes import BOX, LEFT, Scene

    fg = ForegroundTask(((1, BOX),), 0)

    def episode_log(fam, i):   # served or not by the parity of the index: the logs differ per episode
        sc = Scene(1000).move_arm(LEFT, 40, 160)
        return (sc.stow(LEFT, 1, 50, 150, BOX, 152) if i % 2 == 0 else sc).log(fam, foreground=fg, episode=i)

    ran, kill = [], {"after": None}

    def fake(env, agents, comp, cfg, *, ticks, batch, families, keep_runs, skip, on_batch):
        plan = [(f, i) for f in families for i in range(cfg.episodes_per_family) if (f, i) not in skip[0]]
        logs = []
        for b0 in range(0, len(plan), batch):
            part = [episode_log(f, i) for f, i in plan[b0:b0 + batch]]
            ran.extend((f, i) for f, i in plan[b0:b0 + batch])
            logs += part
            on_batch([(0, lg) for lg in part])
            if kill["after"] is not None and len(ran) >= kill["after"]:
                raise KeyboardInterrupt
        return [logs], [{"episodes": len(logs), "episodes_per_s": 1.0, "nan_resets": 0, "contact_full_ticks": 0,
                         "rollout_rows": 1, "rollout_agents": [0], "model_blocks": False}]

    monkeypatch.setattr(online, "evaluate_rows", fake)
    cfg = config_lib.override(config_lib.preset("tiny"), {"stream.skill_ticks": "200"})
    st = suites._setup(cfg, None, 3, (suites.baselines.ORACLE,), None, 2, 1000, ("A", "C"))
    path = tmp_path / "whole" / "logs" / "oracle_human.jsonl"
    suites._evaluate_rows(st, tmp_path / "whole", ("A", "C"), None)
    whole = path.read_text()
    assert len(whole.splitlines()) == 6 and ran == [("A", 0), ("A", 1), ("A", 2), ("C", 0), ("C", 1), ("C", 2)]

    ran.clear()
    kill["after"] = 2
    with pytest.raises(KeyboardInterrupt):
        suites._evaluate_rows(st, tmp_path / "cut", ("A", "C"), None)
    cut = tmp_path / "cut" / "logs" / "oracle_human.jsonl"
    assert cut.read_text() == "".join(whole.splitlines(keepends=True)[:2])     # the first batch was kept
    with open(cut, "a") as f:
        f.write(whole.splitlines()[2][:500])                                     # a torn append
    ran.clear()
    kill["after"] = None
    with pytest.warns(RuntimeWarning, match="torn last line"):
        _, extra, _, _ = suites._evaluate_rows(st, tmp_path / "cut", ("A", "C"), None, resume=True)
    assert ran == [("A", 2), ("C", 0), ("C", 1), ("C", 2)]
    assert extra[suites.baselines.ORACLE]["resumed_with"] == 2 and extra[suites.baselines.ORACLE]["episodes"] == 6
    assert cut.read_text() == whole

    # a finished run of 1 episode per family saves its statistics; the run growing it to 3 is cut right
    # after its last batch's logs (all 6 planned episodes kept, its statistics never saved): a resume
    # reads the row back, counting the 6 episodes it has, and says the saved figures cover 2
    st1 = suites._setup(cfg, None, 1, (suites.baselines.ORACLE,), None, 2, 1000, ("A", "C"))
    ran.clear()
    suites._evaluate_rows(st1, tmp_path / "grown", ("A", "C"), None)
    kill["after"] = 6                 # 2 episodes of the first run + the 4 it adds
    with pytest.raises(KeyboardInterrupt):
        suites._evaluate_rows(st, tmp_path / "grown", ("A", "C"), None, resume=True)
    grown = tmp_path / "grown" / "logs" / "oracle_human.jsonl"
    assert sorted(grown.read_text().splitlines()) == sorted(whole.splitlines())   # appended, not yet in plan order
    ran.clear()
    _, extra, _, _ = suites._evaluate_rows(st, tmp_path / "grown", ("A", "C"), None, resume=True)
    assert ran == [] and extra[suites.baselines.ORACLE]["read_back"]
    assert extra[suites.baselines.ORACLE]["episodes"] == 6 and extra[suites.baselines.ORACLE]["stats_over_episodes"] == 2
    _, extra, _, _ = suites._evaluate_rows(st, tmp_path / "cut", ("A", "C"), None, resume=True)
    assert extra[suites.baselines.ORACLE]["episodes"] == 6 and "stats_over_episodes" not in extra[suites.baselines.ORACLE]


@pytest.mark.slow   # about 2 min cold; the parts are checked fast in test_policy / test_baselines
def test_switchable_rows_as_one_rollout_equal_the_rows_run_alone(tmp_path):
    """Three switchable rows (ARMS; Fixed-rate: memory, embodied state and backbone stride differ;
    Recognition→Controller: its naive controller forces the decisions) run as ONE rollout (batch 2 over
    (row, family B, episode): each batch mixes the rows) write exactly the logs, kept readouts and
    episode counts each row gives alone at the same batch; resume reads the complete rows back and
    reruns only a missing one. Fresh tiny weights (no checkpoint), 30 ticks."""
    import numpy as np

    from eval import baselines as B

    fixed = "Fixed-rate VLA (sliding window)"
    cfg = config_lib.override(config_lib.preset("tiny"), {"stream.skill_ticks": "6"})
    st = suites._setup(cfg, None, 2, (B.ORACLE_DECISIONS,), None, 2, 30, ("B",))
    group = st._replace(rows=(B.ARMS, fixed, B.RECOGNITION_CONTROLLER))
    keep = ("backbone_called",)
    _, extra, _, kept = suites._evaluate_rows(group, tmp_path / "group", ("B",), None, keep_records=keep)
    assert [extra[r]["rollout_rows"] for r in group.rows] == [3, 3, 3]
    assert extra[B.ARMS]["rollout_group"] == f"{B.ARMS} + {fixed} + {B.RECOGNITION_CONTROLLER}"
    assert extra[B.ARMS]["episodes"] == 2
    logs = {r: (tmp_path / "group" / "logs" / f"{suites.slug(r)}.jsonl").read_text() for r in group.rows}
    assert len(set(logs.values())) == 3                          # the rows act differently
    for r in group.rows:
        _, ex1, _, kept1 = suites._evaluate_rows(st._replace(rows=(r,)), tmp_path / "seq", ("B",), None,
                                                 keep_records=keep)
        assert ex1[r]["rollout_rows"] == 1 and ex1[r]["episodes"] == 2
        name = f"{suites.slug(r)}.jsonl"
        assert (tmp_path / "group" / "logs" / name).read_text() == (tmp_path / "seq" / "logs" / name).read_text(), r
        np.testing.assert_array_equal(kept[r]["backbone_called"], kept1[r]["backbone_called"])
    assert kept[B.ARMS]["backbone_called"].shape == (2, 30)
    assert not np.array_equal(kept[B.ARMS]["backbone_called"], kept[fixed]["backbone_called"])  # rows differ
    # resume: both rows complete -> read back; one removed -> only that row runs (alone), same logs
    (tmp_path / "group" / "logs" / f"{suites.slug(fixed)}.jsonl").unlink()
    _, ex2, _, _ = suites._evaluate_rows(group, tmp_path / "group", ("B",), None, resume=True)
    assert ex2[B.ARMS].get("read_back") and not ex2[fixed].get("read_back") and ex2[fixed]["rollout_rows"] == 1
    name = f"{suites.slug(fixed)}.jsonl"
    assert (tmp_path / "group" / "logs" / name).read_text() == (tmp_path / "seq" / "logs" / name).read_text()
    # resume with one episode of a row kept: only the other runs, and the file is the whole run's again
    path = tmp_path / "group" / "logs" / name
    path.write_text(path.read_text().splitlines(keepends=True)[0])
    _, ex3, _, _ = suites._evaluate_rows(group, tmp_path / "group", ("B",), None, resume=True)
    assert ex3[fixed]["resumed_with"] == 1 and ex3[fixed]["episodes"] == 2
    assert path.read_text() == (tmp_path / "seq" / "logs" / name).read_text()


def test_probe_rows_are_checked_before_anything_runs():
    with pytest.raises(ConfigError, match="--probe-rows.*Oracle"):
        suites.check_probe_rows(["ARMS", "Oracle / Human"])
    with pytest.raises(ConfigError, match="did you mean 'ARMS'"):
        suites.run_table2("unused", rows=["ARMS"], probe=["ARM"])
    assert suites.default_probe_rows(("SwitchVLA", "ARMS", "Oracle / Human")) == ("ARMS",)


def test_a_row_forcing_one_module_needs_a_checkpoint(tmp_path):
    """Only the row with every module forced runs on fresh weights; one forcing the gate alone reads
    the rest of its decisions from a trained run."""
    from eval import baselines as B
    cfg = config_lib.preset("tiny")
    with pytest.raises(ConfigError, match="--ckpt: rows ARMS with oracle gate need a trained run"):
        suites._setup(cfg, None, 1, (B.ORACLE_DECISIONS, "ARMS with oracle gate"), None, 2, 30, ("B",))


@pytest.mark.slow
def test_table2_sets_the_probe_beside_the_online_rows(tmp_path, monkeypatch):
    """The probe of a learned row (fresh tiny weights: the oracle acts, the policy perceives) is scored,
    saved beside the row's logs, read back on resume without a rollout, and reported."""
    from eval import baselines as B
    from eval import probe

    cfg = config_lib.override(config_lib.preset("tiny"), {"stream.skill_ticks": "6"})
    st = suites._setup(cfg, None, 1, (B.ORACLE_DECISIONS,), None, 2, 30, ("B",))
    got = suites.probe_rows(st, tmp_path, (B.ARMS,), ("B",))
    s = got[B.ARMS]
    assert s["episodes"] == 1 and s["families"] == "B" and s["ticks"] == 30
    assert s["primitive"] is None or 0.0 <= s["primitive"] <= 100.0
    assert (tmp_path / "logs" / "arms.probe.json").exists()
    monkeypatch.setattr(probe, "run_probe", lambda *a, **k: pytest.fail("resume must read the scores back"))
    assert suites.probe_rows(st, tmp_path, (B.ARMS,), ("B",), resume=True) == got
    results, extra, failures, _ = suites._evaluate_rows(st._replace(rows=(B.ORACLE_DECISIONS,)), tmp_path,
                                                        ("B",), None)
    part = suites.RowResults(st._replace(rows=(B.ORACLE_DECISIONS,)), results, extra, failures)
    text = suites.write_table2(tmp_path, [part], families=("B",), video=False, probe=got).read_text()
    assert "## Probe vs Online" in text and "| ARMS |" in text.split("## Probe vs Online")[1]


def _fake_run(path, cfg, seed):
    """A training run directory holding freshly initialised policy params (config.json + one checkpoint)."""
    import jax

    from arms_jax import checkpoint
    from arms_jax.policy import Policy
    from sim_mjx.scene import build_scene

    scene = build_scene(config_lib.override(cfg, {"sim.num_slots": "8"}).sim)
    params = Policy(cfg.policy, cfg.model, scene.num_slots, scene).init_params(jax.random.PRNGKey(seed))
    config_lib.save(cfg, path / "config.json")
    checkpoint.save(path / "checkpoints", 7, {"state": {"params": params}}, config=config_lib.to_dict(cfg))
    return params


def test_a_row_with_its_own_run_reads_its_weights_and_runs_apart(tmp_path):
    """`--row-ckpt MemoryVLA=RUN2` (a run trained as the row, `arms train --row MemoryVLA`): that row's
    agent holds RUN2's weights and the row's config, the other rows the main run's; under tiny its
    16-entry memory is another program, so it runs apart (a row on its own weights and the same program
    joins the group as a model block: test_rows_on_their_own_weights_run_as_model_blocks_equal_to_alone).
    Bad names fail before anything is built."""
    import dataclasses

    import numpy as np

    from eval import baselines as B
    from eval import online

    base = config_lib.override(config_lib.preset("tiny"), {"stream.skill_ticks": "6"})
    mem_cfg = dataclasses.replace(base, policy=B.row_config("MemoryVLA", base.policy))
    assert B.trained_as("MemoryVLA", mem_cfg.policy) and not B.trained_as("MemoryVLA", base.policy)
    main = _fake_run(tmp_path / "main", base, 0)
    own = _fake_run(tmp_path / "mem", mem_cfg, 1)
    rows = (B.ARMS, "w/o memory module", "MemoryVLA")
    st = suites._setup(base, str(tmp_path / "main"), 1, rows, None, 2, 30, ("B",),
                       row_ckpts={"MemoryVLA": str(tmp_path / "mem")})
    agents = [suites._agent(st, r, None) for r in rows]
    def same(a, b):    # every model weight equal
        la, lb = jax_leaves(a.get("policy", a)["model"]), jax_leaves(b.get("policy", b)["model"])
        return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))
    assert same(agents[0].params, main) and same(agents[1].params, main) and same(agents[2].params, own)
    assert not same(main, own)
    assert online.group_agents(agents) == [[0, 1], [2]]
    assert any("MemoryVLA: its own run" in n and "trained as the row" in n for n in st.notes)
    with pytest.raises(ConfigError, match="--row-ckpt: expected a learned row.*did you mean 'MemoryVLA'"):
        suites._setup(base, str(tmp_path / "main"), 1, rows, None, 2, 30, ("B",), row_ckpts={"MemoryVL": "x"})
    with pytest.raises(ConfigError, match="not among the rows run"):
        suites._setup(base, str(tmp_path / "main"), 1, rows[:2], None, 2, 30, ("B",), row_ckpts={"MemoryVLA": "x"})
    with pytest.raises(suites.CheckpointError, match="config.json"):
        suites._setup(base, str(tmp_path / "main"), 1, rows, None, 2, 30, ("B",),
                      row_ckpts={"MemoryVLA": str(tmp_path / "nothing")})


def jax_leaves(tree):
    import jax
    return jax.tree.leaves(tree)


def test_train_row_flag_sets_the_rows_policy_config(monkeypatch, tmp_path):
    """`arms train --row MemoryVLA` trains with the row's PolicyConfig; the Oracle cannot be trained."""
    from arms_jax.cli import main as arms_main
    from eval import baselines as B
    from train import loop

    seen = {}

    def fake_train(cfg, data, out, **kw):
        seen["policy"] = cfg.policy
        raise SystemExit(0)

    monkeypatch.setattr(loop, "train", fake_train)
    with pytest.raises(SystemExit):
        arms_main(["train", "--preset", "tiny", "--source", "live", "--out", str(tmp_path / "r"), "--row", "MemoryVLA"])
    assert seen["policy"] == B.row_config("MemoryVLA", config_lib.preset("tiny").policy)
    assert seen["policy"].memory_mode == "no_agent_tags" and seen["policy"].hard_interrupt
    assert arms_main(["train", "--preset", "tiny", "--source", "live", "--out", str(tmp_path / "r"),
                      "--row", "Oracle / Human"]) != 0


@pytest.mark.slow   # about 2 min cold: the tiny policy on physics, twice
def test_rows_on_their_own_weights_run_as_model_blocks_equal_to_alone(tmp_path):
    """ARMS and SwitchVLA on different weights (as with `arms train --rows`) share one program, so they
    run as ONE rollout in model blocks (each block its row's weights); each row's logs equal its own
    rollout at the block's batch size: every discrete fact exactly, the float ones (arm distance and
    speed, from physics the block axis batches differently) to float32 rounding. Fresh tiny weights
    from two seeds, 30 ticks."""
    import jax
    import numpy as np

    from arms_jax.policy import Policy
    from eval import baselines as B
    from eval import online
    from eval.rollout_log import to_dict

    cfg = config_lib.override(config_lib.preset("tiny"), {"stream.skill_ticks": "6"})
    st = suites._setup(cfg, None, 2, (B.ORACLE_DECISIONS,), None, 2, 30, ("B",))
    policy = Policy(cfg.policy, cfg.model, st.env.scene.num_slots, st.env.scene)
    w = [policy.init_params(jax.random.PRNGKey(k)) for k in (0, 1)]
    agents = [B.make_agent(r, Policy, cfg.policy, cfg.model, p, st.env.scene, st.ecfg.split)
              for r, p in ((B.ARMS, w[0]), ("SwitchVLA", w[1]))]
    assert online.group_agents(agents) == [[0, 1]] and online.model_index(agents) == [0, 1]
    logs, stats = online.evaluate_rows(st.env, agents, st.comp, st.ecfg, ticks=30, batch=4, families=("B",),
                                       keep_runs=True, model_blocks=True)
    assert [s["rollout_rows"] for s in stats] == [2, 2] and [len(x) for x in logs] == [2, 2]
    for k, a in enumerate(agents):
        alone, st1 = online.evaluate(st.env, a, st.comp, st.ecfg, ticks=30, batch=2, families=("B",),
                                     keep_runs=True)
        for x, y in zip(alone, logs[k]):
            dx, dy = to_dict(x), to_dict(y)
            ax, ay = dx.pop("arrays"), dy.pop("arrays")
            assert dx == dy and ax.keys() == ay.keys(), a.name
            for name in ax:
                if ax[name]["dtype"].startswith("float"):
                    np.testing.assert_allclose(getattr(y, name), getattr(x, name), atol=1e-5, err_msg=name)
                else:
                    assert ax[name] == ay[name], (a.name, name)
        np.testing.assert_array_equal(st1["records"]["backbone_called"], stats[k]["records"]["backbone_called"])


def test_compile_ahead_compiles_the_later_group_on_a_thread_before_it_runs(tmp_path, monkeypatch):
    """eval.compile_ahead=true, two rollout groups (ARMS; the Oracle on its own env): the Oracle's
    programs are compiled (`online.compile_rows`, with exactly the arguments its rollout then gets) on
    the compile-ahead thread, started before ARMS runs and finished before the Oracle runs; false
    compiles nothing ahead; a compile that fails is a warning and the suite goes on. The rollouts are
    stand-ins (hand-built logs): tests/test_online.py checks that compile_rows leaves its rollout
    nothing to compile."""
    import threading

    from eval import baselines as B
    from eval import online
    from eval.rollout_log import ForegroundTask
    from rollout_scenes import BOX, LEFT, Scene

    fg = ForegroundTask(((1, BOX),), 0)
    events, calls = [], {}
    started, first_ran = threading.Event(), threading.Event()   # the interleaving, without timing races

    def fake_eval(env, agents, comp, cfg, *, ticks, batch, families, keep_runs, skip, on_batch):
        names = tuple(a.name for a in agents)
        if cfg.compile_ahead and not first_ran.is_set():
            assert started.wait(30)        # the first group runs while the later one compiles
        events.append(("evaluate", names, threading.current_thread().name))
        first_ran.set()
        calls[("evaluate", names)] = dict(env=env, agents=agents, comp=comp, cfg=cfg, ticks=ticks, batch=batch,
                                          families=families, skip=skip)
        logs = [[Scene(1000).move_arm(LEFT, 40, 160).log(f, foreground=fg, episode=i) for f in families
                 for i in range(cfg.episodes_per_family)] for _ in agents]
        return logs, [{"episodes": len(lg), "episodes_per_s": 1.0, "nan_resets": 0, "contact_full_ticks": 0,
                       "rollout_rows": len(agents), "rollout_agents": list(range(len(agents))),
                       "model_blocks": False} for lg in logs]

    def fake_compile(**kw):
        names = tuple(a.name for a in kw["agents"])
        events.append(("compile", names, threading.current_thread().name))
        calls[("compile", names)] = kw
        started.set()
        assert first_ran.wait(30)          # still compiling while the first group runs
        if fail["now"]:
            raise RuntimeError("no memory")
        events.append(("compiled", names, threading.current_thread().name))
        return 1

    monkeypatch.setattr(online, "evaluate_rows", fake_eval)
    monkeypatch.setattr(online, "compile_rows", fake_compile)
    fail = {"now": False}
    cfg = config_lib.override(config_lib.preset("tiny"), {"stream.skill_ticks": "200", "eval.compile_ahead": "true"})
    st = suites._setup(cfg, None, 2, (B.ORACLE_DECISIONS, B.ORACLE), None, 2, 1000, ("A",))
    st = st._replace(rows=(B.ARMS, B.ORACLE))
    suites._evaluate_rows(st, tmp_path / "on", ("A",), None)
    oracle = next(n for kind, n, _ in events if kind == "compile")
    assert [(k, n == oracle) for k, n, _ in events] == [("compile", True), ("evaluate", False), ("compiled", True),
                                                          ("evaluate", True)]
    assert all(t == "arms-compile-ahead" for k, _, t in events if k != "evaluate")
    assert all(t == threading.current_thread().name for k, _, t in events if k == "evaluate")
    assert calls[("compile", oracle)] == calls[("evaluate", oracle)]      # the same env, agents, batch, plan

    events.clear()
    started.clear()
    first_ran.clear()
    fail["now"] = True
    with pytest.warns(RuntimeWarning, match="compile_ahead: compiling Oracle / Human ahead failed.*no memory"):
        suites._evaluate_rows(st, tmp_path / "failed", ("A",), None)
    assert [k for k, _, _ in events] == ["compile", "evaluate", "evaluate"]

    events.clear()
    off = st._replace(ecfg=dataclasses.replace(st.ecfg, compile_ahead=False))
    suites._evaluate_rows(off, tmp_path / "off", ("A",), None)
    assert [k for k, _, _ in events] == ["evaluate", "evaluate"]
