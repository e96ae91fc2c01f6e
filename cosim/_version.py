"""The version of rnfc-cosim: the one place it is written (pyproject.toml reads it from here).

`cosim.__version__` is this without `importlib.metadata`, whose import alone costs a command
about 30 ms of start-up (tests/test_packaging.py checks that the installed metadata agrees).
"""
__version__ = "0.1.0"
