"""The `arms` command: one subcommand per capability (see `arms --help`).

Every subcommand accepts `--preset NAME`, `--config FILE` and dotted config
overrides (`--train.lr 3e-4`), resolved by `arms_jax.config.resolve`.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import pkgutil
import sys
import warnings
from pathlib import Path
from typing import Iterator, Optional, Sequence

from arms_jax.plumbing.errors import ArmsError, ConfigError, did_you_mean, is_device_oom

_EPILOG = """config:
  every command takes --preset {tiny,compact,small,base,pi05}, --config FILE (YAML/JSON)
  and overrides of any field as --section.field VALUE, e.g. --train.lr 3e-4
  (sections: model, sim, stream, data, train, eval, policy)
"""


def _commands() -> dict[str, object]:
    import arms_jax.commands as pkg
    out = {}
    for m in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if m.name.startswith("_"):
            continue
        mod = importlib.import_module(f"arms_jax.commands.{m.name}")
        out[getattr(mod, "NAME", m.name.replace("_", "-"))] = mod
    return out


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every discovered subcommand."""
    parser = argparse.ArgumentParser(
        prog="arms", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_EPILOG,
        description="ARMS-JAX: always-on dual-arm policies that watch, recall and act, in JAX/MJX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod in _commands().items():
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP, epilog=_EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--preset", default=None, help="named preset for every config section (default: tiny)")
        p.add_argument("--config", default=None, metavar="FILE", help="YAML/JSON run config (or a run dir)")
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run, _parser=p, _oom_hint=getattr(mod, "oom_hint", None))
    return parser


def _take_common_options(args: argparse.Namespace, rest: list[str]) -> list[str]:
    """--preset / --config given after a command's action (`arms data build --config F`), where
    argparse leaves them unparsed: read them into `args` as if given before it."""
    out, i = [], 0
    while i < len(rest):
        a = rest[i]
        name, eq, val = a.partition("=")
        if name in ("--preset", "--config"):
            if not eq:
                if i + 1 >= len(rest):
                    args._parser.error(f"argument {name}: expected one argument")
                val, i = rest[i + 1], i + 1
            setattr(args, name[2:], val)
        else:
            out.append(a)
        i += 1
    return out


_PACKAGES = ("arms_jax", "eval", "models", "sim_mjx", "train")


@contextlib.contextmanager
def _one_line_warnings(command: str) -> Iterator[None]:
    """The project's own warnings (raised in its files, or of its warning classes) print as
    `arms CMD: warning: MESSAGE`, without Python's file:line and the echoed `warnings.warn(...)`
    source line; other packages' as Python prints them."""
    root = Path(__file__).resolve().parent.parent
    default = warnings.formatwarning

    def fmt(message, category, filename, lineno, line=None):
        ours = category.__module__.split(".")[0] in _PACKAGES   # ours even when stacklevel names the caller
        if not ours:
            try:
                ours = Path(filename).resolve().relative_to(root).parts[0] in _PACKAGES
            except (ValueError, IndexError, OSError):
                pass
        return f"arms {command}: warning: {message}\n" if ours else default(message, category, filename, lineno, line)

    warnings.formatwarning = fmt
    try:
        yield
    finally:
        warnings.formatwarning = default


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the `arms` console script; returns the exit code."""
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    sub: argparse.ArgumentParser = args._parser
    rest = _take_common_options(args, list(rest))
    from arms_jax import config
    try:
        overrides = config.parse_override_args(list(rest))
        args.cfg = config.resolve(args.preset, args.config, overrides)
    except ConfigError as e:
        msg = str(e)
        first = rest[0] if rest else ""
        if first.startswith("-") and "." not in first:
            msg += did_you_mean(first.split("=")[0], sub._option_string_actions)
        sub.error(msg)  # exits 2 with the subcommand's usage
    try:
        with _one_line_warnings(args.command):
            return int(args._run(args) or 0)
    except ArmsError as e:
        print(f"arms {args.command}: error: {e}", file=sys.stderr)
        return 1
    except Exception as e:
        if not is_device_oom(e):
            raise
        # XLA's own message is a traceback ending in a byte count; say which flags use less memory
        what = str(e).strip().splitlines()[0][:200]
        hint = args._oom_hint(args) if args._oom_hint else ""
        print(f"arms {args.command}: error: the device ran out of memory ({what})" + (f"; {hint}" if hint else ""),
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"arms {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
