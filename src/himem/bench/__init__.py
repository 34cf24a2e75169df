"""Benchmarks whose simulators live in their own environments: the policy is served from ours, the benchmark runs
as a thin client in its own venv (``make env-<benchmark>``), and the two talk openpi's protocol (``himem serve``)."""
