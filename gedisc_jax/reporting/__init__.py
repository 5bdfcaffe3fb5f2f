"""Reporting: the run-directory files (``results``), comparison tables and figures (``report``),
statistics over seeds (``stats``) and console output (``console``)."""
