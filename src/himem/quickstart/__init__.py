"""``himem quickstart``: the main job (collect -> flow -> Stage I -> II -> III + ablations -> eval -> report)."""
