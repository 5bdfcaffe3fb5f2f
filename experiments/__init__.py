"""Command-line experiments: python -m experiments.run (one env and algorithm), experiments.compare
(envs × algorithms or ablation variants, figures, tables), experiments.plot (figures and tables again)."""
import os as _os

# XLA:CPU can hang with vmapped seeds under the default scheduler (shared/NOTES-PLATFORM.md); the flag
# must be set before jax is imported. It is harmless on GPU.
_flag = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if _flag.split("=")[0] not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

from gedisc_jax.host.startup import quiet_known_noise as _quiet  # noqa: E402 (after the flag: it imports jax)

_quiet()  # Brax's "not maintained" warning and mujoco's "Failed to import warp" lines, before either is imported
