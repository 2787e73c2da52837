"""A run directory and what happens in it: the training loop, checkpoints and exact resume, metrics,
evaluation, the policy a run saved, progress lines and the benchmark."""
