"""Host side: running compiled programs (``runner``), checkpoints, sweeps (``sweep``), process start-up, and
the commands' work once their arguments are read (``gedisc_jax.cli``): one run into a run directory
(``training``), a comparison (``compare``), a sweep directory (``sweep_directory``), a campaign (``campaign``).
Nothing here exits the process: faults are raised (``faults.Fault``)."""
