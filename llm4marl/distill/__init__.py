"""Stage three: MAPPO distilled from the LLM teacher (issue 4; not yet written)."""
