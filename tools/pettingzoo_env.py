"""Where `skycell.tools.pettingzoo_env` was before tools/ had sub-packages; the adapter
lives in tools/learn/pettingzoo_env.py. Kept so code written against the old path runs."""

from skycell.tools.learn.pettingzoo_env import SkycellParallelEnv, parallel_env

__all__ = ["SkycellParallelEnv", "parallel_env"]
