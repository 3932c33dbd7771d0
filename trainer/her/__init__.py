"""HER+DDPG, faithful to OpenAI baselines: config and presets, networks, normaliser,
replay with 'future' relabelling, the learner, the env workers (local processes or Ray
actors), the training loop and the run directory it writes."""
