"""`arms` subcommands, one module each.

A command module defines `HELP` (one line), `add_arguments(parser)` and
`run(args) -> int`, and optionally `NAME` (default: the module name with `_`
replaced by `-`). `arms_jax.cli` discovers them, so a capability gets its
subcommand by adding one file here once it works.
"""
