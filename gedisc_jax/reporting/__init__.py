"""Reporting: the run-directory files and their format (``results``), comparison tables and figures
(``report``), a sweep's and a campaign's tables (``sweep_report``, ``campaign_report``), statistics over
seeds (``stats``) and console output (``console``)."""
