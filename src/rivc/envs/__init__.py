"""Tasks: gymnasium environments with the paper's horizons (SPEC §6)."""

from rivc.envs.registry import make_env

__all__ = ["make_env"]
