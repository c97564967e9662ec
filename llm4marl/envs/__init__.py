"""Worlds as PettingZoo ``ParallelEnv``s, their versioned ids, and each agent's memory of its world."""

from llm4marl.envs.adapter import GridParallelEnv
from llm4marl.envs.registry import EnvSpec, env_ids, make, register, resolve, specs

__all__ = ["EnvSpec", "GridParallelEnv", "env_ids", "make", "register", "resolve", "specs"]
