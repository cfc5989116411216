"""Training, evaluation, the one inference path (run_batch / predict), the metric and
checkpoints."""
