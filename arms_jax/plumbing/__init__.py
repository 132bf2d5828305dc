"""Leaf plumbing shared by every package: errors, JSONL metrics, progress, mesh,
run directories and the compilation cache.

Modules here import nothing else from the project, so `models`, `sim_mjx`,
`train` and `eval` may all use them without an import pointing upward; the rest
of `arms_jax` (policy, memory, runtime, CLI) sits above `models` and `sim_mjx`.
"""
