"""The FMUs' native linux64 launcher (C sources) and the Python worker it starts in non-Python hosts.

Nothing here is imported at run time: ``cosim.fmus.build`` compiles ``launcher.c`` into each
FMU's ``binaries/linux64/<modelIdentifier>.so`` and copies ``worker.py`` into its resources.
See docs/fmus-in-other-tools.md.
"""
