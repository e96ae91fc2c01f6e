"""The project's FMUs as files: building them with pythonfmu, and the variable tables of their docs."""
