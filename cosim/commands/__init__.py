"""One module per ``rnfc-cosim`` sub-command (see :mod:`cosim.cli`)."""
