"""Host side: running compiled programs (``runner``), checkpoints, sweeps, process start-up and the
command-line glue (``cli``) that the experiments/ entry points call."""
