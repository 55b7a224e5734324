"""Evaluation scripts (`python -m eval.system2`, `eval.truth`, `eval.planning`)."""

from vinejax import runtime

# their modules import the environments, and with them mujoco.mjx, before main() runs
# runtime.configure: hold back mjx's notices about its absent Warp backend here
runtime.quiet_mjx_import()
