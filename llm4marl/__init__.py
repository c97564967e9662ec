"""llm4marl: an LLM as a policy prior for multi-agent reinforcement learning.

Stages: ``collect`` (exploratory rollouts to Parquet), ``label`` (LLM teacher distributions over
options, with chain-of-thought prompts and multi-agent debate), ``train`` (MAPPO distilled from the
teacher), ``eval``. Parts: :mod:`llm4marl.envs`, :mod:`llm4marl.pipeline`, :mod:`llm4marl.distill`,
:mod:`llm4marl.datasets`, and the typer CLI in :mod:`llm4marl.cli`.
"""

__version__ = "0.1.0"
