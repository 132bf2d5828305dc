"""sim_mjx: the dual-arm world in MJX (scene, env, expert, streams, oracle, camera, contact queries)."""
import contextlib as _contextlib
import io as _io


def _import_mjx_quietly() -> None:
    """Import mujoco.mjx without its two stdout lines about the optional Warp backend.

    MJX prints "Failed to import warp: ..." / "Failed to import mujoco_warp: ..." on every
    import where warp-lang is not installed (the CPU install, the test suite); `impl="warp"`
    still reports a missing Warp itself when asked for. Anything else MJX prints is kept.
    """
    buf = _io.StringIO()
    with _contextlib.redirect_stdout(buf):
        import mujoco.mjx  # noqa: F401
    for line in buf.getvalue().splitlines():
        if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
            print(line)


_import_mjx_quietly()
