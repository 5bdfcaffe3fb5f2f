"""Host side: running compiled programs (``runner``), checkpoints, sweeps, process start-up, the
command-line glue (``cli``) and what the experiments/ entry points do (``compare``, ``sweep_cli``,
``campaign``)."""
