"""Reference traces: the FMI cross-check file layout, the generators of the checked-in cases, validation."""
