"""The `arms` command line: help, info, exit codes and messages for bad flags."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from arms_jax import cli


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "info" in out and "--section.field" in out


def test_no_command_prints_help_and_fails(capsys):
    assert cli.main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_info_json(capsys):
    assert cli.main(["info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert set(info["versions"]) >= {"jax", "mujoco", "mujoco-mjx", "brax"}
    assert info["mjx_impls"]["jax"] == "yes" and "warp" in info["mjx_impls"]
    assert info["presets"] == ["tiny", "compact", "small", "base", "pi05"]
    assert info["devices"] and info["devices"][0].startswith("cpu")


@pytest.mark.parametrize("argv, needle", [
    (["info", "--modle", "tiny"], "did you mean '--model'"),
    (["info", "--train.lrr", "1"], "did you mean 'lr'"),
    (["info", "--train.lr", "x"], "train.lr: expected a float"),
    (["info", "--preset", "huge"], "preset: expected one of tiny, compact, small, base, pi05"),
    (["nosuchcommand"], "invalid choice"),
    (["data", "inspect", "somewhere", "--preset", "huge"], "preset: expected one of"),   # after the action
    (["data", "inspect", "somewhere", "--config"], "argument --config: expected one argument"),
])
def test_bad_flags_exit_2_with_message(capsys, argv, needle):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    assert needle in capsys.readouterr().err


def test_console_script_and_module_entry_agree():
    out = subprocess.run([sys.executable, "-m", "arms_jax", "info", "--json"],
                         capture_output=True, text=True, check=True).stdout
    assert json.loads(out)["presets"] == ["tiny", "compact", "small", "base", "pi05"]
    bad = subprocess.run([sys.executable, "-m", "arms_jax", "info", "--bogus"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unrecognized argument '--bogus'" in bad.stderr


def test_info_model_counts_without_allocating(capsys):
    assert cli.main(["info", "--model", "pi05", "--json"]) == 0
    params = json.loads(capsys.readouterr().out)["model"]["params"]
    openpi_total = 3_353_433_872  # openpi's pi0.5, counted from its code (FACTS.md)
    assert abs(params["total"] - openpi_total) / openpi_total < 0.005
    assert cli.main(["info", "--model", "pi5"]) == 1
    assert "did you mean 'pi05'" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["demo", "data", "train", "eval", "export", "rollout", "bench"])
def test_every_capability_has_a_subcommand(capsys, command):
    with pytest.raises(SystemExit) as e:
        cli.main([command, "--help"])
    assert e.value.code == 0 and "usage: arms " + command in capsys.readouterr().out


@pytest.mark.slow
def test_demo_runs_the_whole_pipeline(tmp_path):
    """`arms demo` end to end (about 10 minutes on 2 CPU cores): dataset, run, report all exist."""
    assert cli.main(["demo", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["streams"] == 4 and summary["train_steps"] == 40
    report = (tmp_path / "eval" / "report.md").read_text()
    assert "| ARMS |" in report and "| Oracle / Human |" in report
    # the trained run exports: weights for any safetensors reader, the tick for plain jax
    run = str(tmp_path / "run")
    assert cli.main(["export", run, "--format", "safetensors"]) == 0
    from safetensors.numpy import load_file
    assert "decision/dest/fc1/b" in load_file(str(tmp_path / "run" / "export" / "model.safetensors"))
    assert cli.main(["export", run, "--format", "jax-export"]) == 0
    layout = json.loads((tmp_path / "run" / "export" / "policy_step.json").read_text())
    code = ("import json, sys, numpy as np, jax; d = sys.argv[1]; "
            "e = jax.export.deserialize(bytearray(open(d + '/policy_step.jax', 'rb').read())); "
            "xs = [np.zeros(i['shape'], i['dtype']) for i in json.load(open(d + '/policy_step.json'))['inputs']]; "
            "print(e.call(*xs)[0].shape)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "run" / "export")], capture_output=True,
                         text=True, check=True, cwd=tmp_path).stdout
    assert out.strip() == "(14,)" and len(layout["inputs"]) > 0


def test_bench_bad_flag_is_one_line_naming_it(capsys):
    from eval.bench import main
    assert main(["model", "--mode", "train", "--presets", "tiny", "--batch", "2,x"]) == 1
    err = capsys.readouterr().err
    assert "--batch" in err and "'2,x'" in err and "Traceback" not in err


@pytest.mark.parametrize("flags, named", [(["--write-processes", "0,-1"], "--write-processes"),
                                          (["--parts", "write,upload"], "--parts"),
                                          (["--set", "sim.num_slots"], "--set"),
                                          (["--batch", "0"], "--batch")])
def test_bench_build_bad_flags_are_named(capsys, flags, named):
    from eval.bench import main
    assert main(["build", *flags]) == 1
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err


def test_bench_speedup_is_against_the_first_variant_of_each_group():
    from eval.bench.common import add_speedups
    rows = [{"column": "physics", "batch": 64, "ms": 20.0}, {"column": "physics", "batch": 64, "ms": 10.0},
            {"column": "expert", "batch": 64, "ms": 30.0}, {"column": "physics", "batch": 8, "ms": 4.0},
            {"column": "expert", "batch": 64, "ms": 40.0}]
    add_speedups(rows, "ms", ("column", "batch"))
    assert [r["speedup"] for r in rows] == [1.0, 2.0, 1.0, 1.0, 0.75]


def test_bench_logs_times_every_format_on_the_same_logs(tmp_path, capsys):
    """Both formats round-trip the same synthetic logs (the bench asserts it), the /2 file is smaller,
    and --logs reads a real logs file; a missing one is a one-line error naming the flag."""
    import json

    from eval.bench import main
    assert main(["logs", "--episodes", "4", "--ticks", "300", "--repeats", "1", "--out", str(tmp_path)]) == 0
    rows = [json.loads(line) for line in (tmp_path / "logs.jsonl").read_text().splitlines()]
    assert [r["format"] for r in rows] == ["arms-rollout-log/1", "arms-rollout-log/2"]
    assert rows[1]["MB"] < rows[0]["MB"] and rows[0]["speedup"] == 1.0
    from eval.bench.logs import synthetic_log
    from eval.rollout_log import write_jsonl
    write_jsonl(tmp_path / "row.jsonl", [synthetic_log(0, 50, 3)])
    assert main(["logs", "--logs", str(tmp_path / "row.jsonl"), "--episodes", "3", "--repeats", "1",
                 "--out", str(tmp_path / "b")]) == 0
    assert "1 logs of" in (tmp_path / "b" / "logs.md").read_text()
    capsys.readouterr()
    assert main(["logs", "--logs", str(tmp_path / "none.jsonl")]) == 1
    err = capsys.readouterr().err
    assert "--logs" in err and "Traceback" not in err


@pytest.mark.parametrize("flags, named", [(["--solver", "Newton,PGS"], "--solver"),
                                          (["--contact-budget", "64-16"], "--contact-budget"),
                                          (["--cup-sides", "12,eight"], "--cup-sides"),
                                          (["--cup-sides", "12,20"], "sim.cup_sides")])
def test_bench_sim_bad_flags_are_named(capsys, flags, named):
    from eval.bench import main
    assert main(["sim", "--columns", "physics", *flags]) == 1
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err


def _real_device_oom(*_a, **_k):
    """XLA's own out-of-memory error: a 4 TiB buffer (fails at allocation, nothing is touched)."""
    import jax
    import jax.numpy as jnp
    jax.jit(lambda: jnp.ones((2**42,), jnp.uint8))().block_until_ready()


@pytest.mark.parametrize("argv, flag", [
    (["train", "--source", "live", "--out", "RUN", "--train.batch_size", "6"], "--train.batch_size (now 6)"),
    (["eval", "--ckpt", "RUN", "--batch", "12"], "--batch (now 12 envs"),
])
def test_device_oom_is_one_line_naming_the_batch_flag(capsys, monkeypatch, tmp_path, argv, flag):
    from arms_jax.commands import eval as eval_cmd
    from arms_jax.commands import train as train_cmd
    monkeypatch.setattr(train_cmd, "run", _real_device_oom)
    monkeypatch.setattr(eval_cmd, "run", _real_device_oom)
    argv = [str(tmp_path / a) if a == "RUN" else a for a in argv]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"arms {argv[0]}: error: the device ran out of memory (RESOURCE_EXHAUSTED"), err
    assert flag in err, err


def test_other_runtime_errors_still_raise(monkeypatch):
    from arms_jax.commands import info

    def boom(_args):
        raise RuntimeError("not a memory problem")
    monkeypatch.setattr(info, "run", boom)
    with pytest.raises(RuntimeError, match="not a memory problem"):
        cli.main(["info"])


def test_project_warnings_are_one_line_others_as_python_prints_them(tmp_path):
    # a subprocess: pytest records warnings itself, so only a plain process shows what a user sees
    code = (
        "import sys, warnings\n"
        "from arms_jax import cli\n"
        "from arms_jax.commands import info\n"
        "from eval import suites\n"
        "from models import tokenizer\n"
        "def run(args):\n"
        "    warnings.warn_explicit('logs/arms.jsonl: holds other episodes', RuntimeWarning,\n"
        "                           suites.__file__, 221)\n"                    # raised in a project file
        "    tokenizer.warn_if_cut('x' * 20, 8, 3, 'policy.instr_len')\n"      # a project class, any file
        "    warnings.warn_explicit('from elsewhere', UserWarning, '/elsewhere/lib.py', 1)\n"
        "    return 0\n"
        "info.run = run\n"
        "sys.exit(cli.main(['info']))\n")
    r = subprocess.run([sys.executable, "-W", "always", "-c", code], capture_output=True, text=True,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines[0] == "arms info: warning: logs/arms.jsonl: holds other episodes", r.stderr
    assert lines[1].startswith("arms info: warning: policy.instr_len=8: an instruction of 20 bytes is cut to 5"), r.stderr
    assert lines[2].startswith("/elsewhere/lib.py:1: UserWarning: from elsewhere"), r.stderr
    assert len(lines) == 3, r.stderr          # no echoed source lines
