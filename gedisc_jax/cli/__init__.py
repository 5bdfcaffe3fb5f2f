"""The command line: reading each command's arguments (``arguments``, and one module per command: ``run``,
``compare``, ``sweep``, ``campaign``, ``plot``) and ending the process (``process``). The only package that
exits the process: everything below it raises (``faults.Fault``, a bad input ``faults.BadInput``), and
``process`` prints the one line and exits with the fault's code."""
