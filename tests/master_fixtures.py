"""Small generic FMUs for the master's tests (not ours: plain pythonfmu slaves).

Each slave is kept as source text, written to a file with a unique module name and
either built into an FMU with pythonfmu (:func:`build_fmu`) or imported for the
in-process slave (:func:`import_slave`).  Unique names matter: pythonfmu imports the
slave module by name into the one ``sys.modules`` of the process.

* ``Lag``: first-order lag ``x' = -a x + u`` stepped exactly under zero-order hold,
  ``x(t+h) = e^{-a h} x + (1 - e^{-a h}) u / a``.  It can fail on purpose at
  ``t >= fail_at`` (``fail_mode`` 0: exception -> fatal, 1: returns False -> discard),
  after logging a message.
* ``Gain``: ``y = k u`` (direct feedthrough, so init-mode outputs follow inputs), a
  Boolean input ``enable`` and an Integer output ``steps``.
"""
from __future__ import annotations

import importlib.util
import math
import sys
import textwrap
from pathlib import Path

LAG_SOURCE = textwrap.dedent('''
    import math
    from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real, Integer
    from pythonfmu.enums import Fmi2Status


    class Lag(Fmi2Slave):
        author = "rnfc-cosim tests"
        description = "first-order lag, exact under zero-order hold"

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.u = 0.0
            self.x = 0.0
            self.a = 1.0
            self.fail_at = -1.0
            self.fail_mode = 0
            self.register_variable(Real("u", causality=Fmi2Causality.input))
            self.register_variable(Real("x", causality=Fmi2Causality.output))
            self.register_variable(Real("a", causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable))
            self.register_variable(Real("x0", causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.fixed,
                                        getter=lambda: self.x0, setter=self._set_x0))
            self.register_variable(Real("fail_at", causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.fixed))
            self.register_variable(Integer("fail_mode", causality=Fmi2Causality.parameter,
                                           variability=Fmi2Variability.fixed))
            self.x0 = 0.0

        def _set_x0(self, value):
            self.x0 = value
            self.x = value

        def do_step(self, current_time, step_size):
            if self.fail_at >= 0 and current_time >= self.fail_at - 1e-12:
                self.log(f"lag gave up at t = {current_time:.6g} s on purpose", Fmi2Status.error)
                if self.fail_mode == 1:
                    return False
                raise RuntimeError("deliberate failure in Lag.do_step")
            decay = math.exp(-self.a * step_size)
            self.x = decay * self.x + (1.0 - decay) * self.u / self.a
            return True
''')

GAIN_SOURCE = textwrap.dedent('''
    from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real


    class Gain(Fmi2Slave):
        author = "rnfc-cosim tests"
        description = "y = k u, with a Boolean enable input and an Integer step counter"

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.u = 0.0
            self.k = 1.0
            self.enable = True
            self.steps = 0
            self.register_variable(Real("u", causality=Fmi2Causality.input))
            self.register_variable(Boolean("enable", causality=Fmi2Causality.input,
                                           variability=Fmi2Variability.discrete))
            self.register_variable(Real("y", causality=Fmi2Causality.output,
                                        getter=lambda: self.k * self.u if self.enable else 0.0))
            self.register_variable(Integer("steps", causality=Fmi2Causality.output,
                                           variability=Fmi2Variability.discrete))
            self.register_variable(Real("k", causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable))

        def do_step(self, current_time, step_size):
            self.steps += 1
            return True
''')

SOURCES = {"Lag": LAG_SOURCE, "Gain": GAIN_SOURCE}


def write_source(model: str, directory: Path, module_name: str) -> Path:
    """Write the slave `model` as ``directory/module_name.py``."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{module_name}.py"
    path.write_text(SOURCES[model])
    return path


def build_fmu(model: str, directory: Path, *, module_name: str, variable_step: bool = True) -> Path:
    """Build the slave `model` into ``directory/<module_name>.fmu`` with pythonfmu."""
    from pythonfmu.builder import FmuBuilder

    script = write_source(model, directory / "src", module_name)
    options = {} if variable_step else {"canHandleVariableCommunicationStepSize": False}
    return Path(FmuBuilder.build_FMU(script, dest=directory, **options))


def import_slave(model: str, directory: Path, *, module_name: str) -> type:
    """Import the slave `model` under `module_name` (registered in sys.modules) and return its class."""
    if module_name in sys.modules:
        return getattr(sys.modules[module_name], model)
    path = write_source(model, directory, module_name)
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return getattr(module, model)


def lag_step(x: float, u: float, a: float, h: float) -> float:
    """The Lag's exact zero-order-hold update, for expected values in tests."""
    decay = math.exp(-a * h)
    return decay * x + (1.0 - decay) * u / a


def paper_system(built_fmus: dict):
    """experiments/paper.toml with the FMUs of the session fixture ``built_fmus``.

    Hook for the agreement test against fmu_src/closed_loop.py: e.g.
    ``cosim.simulate(paper_system(built_fmus).replace(stop_time=0.5, algorithm="jacobi"))``.
    """
    import cosim

    config = Path(__file__).resolve().parents[1] / "experiments" / "paper.toml"
    return cosim.load_system(config, fmu_paths={"plant": built_fmus["PendulumPlant"],
                                                "controller": built_fmus["RNFCController"]})
