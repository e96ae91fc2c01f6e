"""The execution: owns the instances, the time, the step counter and the initialisation.

Time is never accumulated: base step ``k`` starts at ``t_k = t0 + k h``.  The run
has ``K`` base steps; when ``stop - t0`` is not a multiple of ``h`` the last one
ends at ``stop`` (shortened).  Instance ``i`` steps at base steps ``k`` with
``k % M_i == 0`` with step size ``M_i h``; its last step ends at ``stop``.

Initialisation protocol (FMI 2.0 sec. 4.2.4, and the project's agreed semantics):

1. ``fmi2Instantiate`` (logging on), ``fmi2SetupExperiment``,
   ``fmi2EnterInitializationMode`` for every instance (configuration order);
2. the configured start values;
3. sweeps in the stepping order: each instance reads the current outputs of its
   sources and sets its connected inputs; repeated until a sweep changes no value
   (at least two sweeps, at most ``init_max_iterations``);
4. ``fmi2ExitInitializationMode`` in the stepping order;
5. the exchange buffer takes every connected output; the first sample (t0) is recorded.

Each base step the execution asks the algorithm to step, then, at output points,
reads the recorded variables and tells the observers.
"""
from __future__ import annotations

import logging
import re
from typing import Callable, Sequence

import numpy as np

from .algorithms import Algorithm, make_algorithm
from .archive import extracted_fmu
from .errors import ConfigError, FMICallError, ParameterError, SimulationError, SimulationTerminated
from .interrupts import DeferredInterrupts
from .observers import Observer
from .slaves import FMUSlave, InProcessSlave, Slave, value_dtype
from .description import SystemDescription

__all__ = ["Execution", "InstanceRuntime", "planned_sample_count"]

_log = logging.getLogger(__name__)


def _kind(var_type: str) -> str:
    return "real" if var_type == "Real" else "int"


class InstanceRuntime:
    """One instance as the algorithm sees it (see :mod:`cosim.master.algorithms`)."""

    __slots__ = ("name", "slave", "multiple", "fetch", "publish", "do_step", "sources",
                 "_macro_step", "_final_start", "_final_size")

    def __init__(self, name: str, slave: Slave, multiple: int):
        self.name = name
        self.slave = slave
        self.multiple = multiple
        self.fetch: Callable[[], None] | None = None
        self.publish: Callable[[], None] | None = None
        self.do_step: Callable[[float, float], None] | None = None
        self.sources: tuple[InstanceRuntime, ...] = ()
        self._macro_step = 0.0
        self._final_start = -1
        self._final_size = 0.0

    def step_size(self, k: int) -> float:
        """Size (s) of this instance's step that starts at base step `k`."""
        return self._final_size if k == self._final_start else self._macro_step

    @property
    def final_step_start(self) -> int:
        """The base step at which this instance's last step starts."""
        return self._final_start


def _chain(calls: Sequence[Callable[[], None]]) -> Callable[[], None] | None:
    if not calls:
        return None
    if len(calls) == 1:
        return calls[0]
    calls = tuple(calls)

    def run_all() -> None:
        for call in calls:
            call()

    return run_all


class Execution:
    """Runs one co-simulation of a :class:`~cosim.master.description.SystemDescription`.

    Use as a context manager, so that every instance is terminated and freed and the
    extracted FMUs are deleted, whatever happens::

        with Execution(system, observers=[recorder]) as execution:
            execution.initialize()
            execution.run()

    Parameters
    ----------
    system : SystemDescription
    observers : sequence of Observer
    algorithm : Algorithm, optional
        Defaults to the one named by ``system.algorithm``.
    """

    def __init__(self, system: SystemDescription, *, observers: Sequence[Observer] = (),
                 algorithm: Algorithm | None = None):
        self.system = system
        self.observers = tuple(observers)
        self.algorithm = algorithm if algorithm is not None else make_algorithm(system.algorithm)
        self.step_index = 0
        self.step_count = system.base_step_count
        self.columns = system.recorded_variables()
        self.initialized = False
        self.finished = False
        self.failed = False
        #: set when an instance ended the run early (fmi2Discard, then fmi2Terminated = true)
        self.stopped_early: SimulationTerminated | None = None
        self.slaves: dict[str, Slave] = {}
        self._runtimes: list[InstanceRuntime] = []
        self._opened = False
        self._closed = False
        self._notified_start = False
        self._row = np.zeros(len(self.columns))
        # (getter, scratch, row columns, step multiple of the instance)
        self._record_reads: list[tuple[Callable[[], None], np.ndarray, np.ndarray, int]] = []
        self._held_reads: tuple = ()
        self._exchange: dict[str, np.ndarray] = {}

    # -- time ----------------------------------------------------------------------------
    def time_at(self, k: int) -> float:
        """t_k = t0 + k h, and exactly ``stop_time`` at the end of a shortened last step."""
        if k >= self.step_count and self.system.shortened_last_step:
            return self.system.stop_time
        return self.system.start_time + k * self.system.step_size

    @property
    def time(self) -> float:
        """The current communication point (s)."""
        return self.time_at(self.step_index)

    # -- life cycle --------------------------------------------------------------------
    def __enter__(self) -> "Execution":
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def open(self) -> None:
        """Extract each FMU once, create and instantiate every instance, plan the exchange."""
        if self._opened:
            return
        self._opened = True
        try:
            for spec in self.system.instances:
                if spec.fmu is not None:
                    unzip_dir = extracted_fmu(spec.fmu, spec.model.sha256,
                                              max_extracted_bytes=self.system.max_extracted_bytes)
                    slave: Slave = FMUSlave(spec.name, spec.model, unzip_dir, fmu_path=spec.fmu)
                else:
                    slave = InProcessSlave(spec.name, spec.model, spec.slave_class)
                self.slaves[spec.name] = slave
                slave.instantiate()
        except (SimulationError, ConfigError):  # ConfigError: the archive or its library path
            self.failed = True
            raise
        except (OSError, ValueError) as exc:
            self.failed = True
            raise SimulationError(f"cannot prepare the instances: {exc}") from exc
        self._plan()

    def _plan(self) -> None:
        """Precompute value-reference arrays, buffers and bound calls (no dicts per step)."""
        system = self.system
        h = system.step_size
        runtimes = {spec.name: InstanceRuntime(spec.name, self.slaves[spec.name], spec.step_multiple)
                    for spec in system.instances}
        # exchange buffer: the distinct connected outputs, contiguous per (instance, type)
        published: dict[str, dict[str, list]] = {spec.name: {} for spec in system.instances}
        for connection in system.connections:
            var = system.variable(connection.source)
            group = published[connection.source_instance].setdefault(var.type, [])
            if var not in group:
                group.append(var)
        sizes = {"real": 0, "int": 0}
        position: dict[str, tuple[str, int]] = {}
        slices: dict[tuple[str, str], tuple[int, int]] = {}
        for name, groups in published.items():
            for var_type, variables in groups.items():
                kind = _kind(var_type)
                start = sizes[kind]
                for offset, var in enumerate(variables):
                    position[f"{name}.{var.name}"] = (kind, start + offset)
                sizes[kind] = start + len(variables)
                slices[(name, var_type)] = (start, sizes[kind])
        self._exchange = {kind: np.zeros(size, dtype=value_dtype("Real" if kind == "real" else "Integer"))
                          for kind, size in sizes.items()}
        for name, groups in published.items():
            slave = self.slaves[name]
            getters = []
            for var_type, variables in groups.items():
                start, stop = slices[(name, var_type)]
                view = self._exchange[_kind(var_type)][start:stop]
                getters.append(slave.make_getter(var_type, [v.value_reference for v in variables], view))
            runtimes[name].publish = _chain(getters)
        # inputs: per (instance, type) one value array, one index array into the buffer
        wanted: dict[str, dict[str, list]] = {spec.name: {} for spec in system.instances}
        for connection in system.connections:
            var = system.variable(connection.target)
            wanted[connection.target_instance].setdefault(var.type, []).append(
                (var.value_reference, position[connection.source]))
        for name, groups in wanted.items():
            slave = self.slaves[name]
            calls = []
            for var_type, pairs in groups.items():
                kind = _kind(var_type)
                indices = np.array([index for _, (_, index) in pairs], dtype=np.intp)
                vrs = [vr for vr, _ in pairs]
                first = int(indices[0])
                if np.array_equal(indices, np.arange(first, first + len(indices))):
                    # the sources lie side by side in the buffer: set straight from it, no copy
                    view = self._exchange[kind][first:first + len(indices)]
                    calls.append(slave.make_setter(var_type, vrs, view))
                else:
                    values = np.zeros(len(pairs), dtype=value_dtype(var_type))
                    setter = slave.make_setter(var_type, vrs, values)
                    calls.append(_gather_then(self._exchange[kind], indices, values, setter))
            runtimes[name].fetch = _chain(calls)
            runtimes[name].sources = tuple(
                runtimes[c.source_instance] for c in system.connections if c.target_instance == name)
            runtimes[name].sources = tuple(dict.fromkeys(runtimes[name].sources))
        # step sizes: M h, and the last step of each instance ends at stop_time
        count = self.step_count
        for spec in system.instances:
            rt = runtimes[spec.name]
            rt.do_step = rt.slave.make_stepper()
            rt._macro_step = spec.step_multiple * h
            rt._final_start = spec.step_multiple * ((count - 1) // spec.step_multiple)
            ends_on_grid = (not system.shortened_last_step) and count % spec.step_multiple == 0
            rt._final_size = (rt._macro_step if ends_on_grid
                              else system.stop_time - (system.start_time + rt._final_start * h))
        self._runtimes = [runtimes[spec.name] for spec in system.instances]
        order = [runtimes[name] for name in system.resolved_order()]
        self._order = order
        self.algorithm.setup(self._runtimes, order)
        # recording: per (instance, type) one getter into a scratch array, scattered into the row
        reads: dict[tuple[str, str], list[tuple[int, int]]] = {}
        for column, qualified in enumerate(self.columns):
            var = system.variable(qualified)
            reads.setdefault((qualified.split(".", 1)[0], var.type), []).append(
                (var.value_reference, column))
        every = system.output_every
        held = []
        for (name, var_type), pairs in reads.items():
            scratch = np.zeros(len(pairs), dtype=value_dtype(var_type))
            getter = self.slaves[name].make_getter(var_type, [vr for vr, _ in pairs], scratch)
            multiple = runtimes[name].multiple
            self._record_reads.append((getter, scratch, np.array([c for _, c in pairs], dtype=np.intp),
                                       multiple))
            if multiple > 1 and every % multiple:
                # some of this instance's communication points are not output points, yet a later
                # output point inside its next macro step shows what it reported there
                held.append((getter, multiple))
        self._held_reads = tuple(held)

    def initialize(self) -> None:
        """Run the initialisation protocol (module docstring) and record the first sample."""
        system = self.system
        if not self._opened:
            self.open()
        # the last communication point is t0 + K h, which can lie an ulp past stop_time when the
        # span is a multiple of h only to rounding (3 x 0.1 > 0.3): an FMU that checks must accept it
        stop_time = max(system.stop_time, self.time_at(self.step_count))
        try:
            for spec in system.instances:
                self.slaves[spec.name].setup_experiment(
                    start_time=system.start_time, stop_time=stop_time, tolerance=system.tolerance)
            # FMI 2.0 sec. 4.2.4: a variable with initial="approx" takes its start value only
            # before fmi2EnterInitializationMode; the others (initial="exact", inputs) after it
            self._set_start_values(approx=True)
            for spec in system.instances:
                self.slaves[spec.name].enter_initialization_mode()
            self._set_start_values(approx=False)
            self._propagate_initial_values()
            for rt in self._order:
                self._refused_parameters(rt.name, rt.slave.exit_initialization_mode)
            for rt in self._runtimes:
                if rt.publish is not None:
                    rt.publish()
        except (SimulationError, ParameterError):
            self.failed = True
            raise
        self.initialized = True
        for observer in self.observers:
            observer.started(columns=self.columns, sample_count=self._planned_samples(), system=system)
        self._notified_start = True
        self._record(0)

    def _set_start_values(self, *, approx: bool) -> None:
        for spec in self.system.instances:
            values = [(spec.model.variable(name), value) for name, value in spec.parameters]
            values = [(var, value) for var, value in values
                      if (var.effective_initial == "approx") == approx]
            if values:
                slave = self.slaves[spec.name]
                self._refused_parameters(spec.name, lambda: slave.set_start_values(values))

    def _refused_parameters(self, name: str, call: Callable[[], None]) -> None:
        """Run `call` (start values, or exit initialisation); an FMU's refusal of its
        parameters becomes a :class:`ParameterError` (exit 2) with one line of text."""
        slave = self.slaves[name]
        slave.hold_log()
        try:
            call()
        except FMICallError as exc:
            refusal = _parameter_refusal(exc, self.system.instance(name), self.system.source)
            slave.release_log(emit=refusal is None)
            if refusal is None:
                raise
            raise refusal from None
        slave.release_log()

    def _propagate_initial_values(self) -> None:
        previous = None
        for sweep in range(self.system.init_max_iterations):
            for rt in self._order:
                for source in rt.sources:
                    source.publish()
                if rt.fetch is not None:
                    rt.fetch()
            snapshot = np.concatenate([self._exchange["real"], self._exchange["int"].astype(np.float64)])
            if previous is not None and np.array_equal(snapshot, previous, equal_nan=True):
                _log.debug("initialisation converged after %d sweeps", sweep + 1)
                return
            previous = snapshot
        raise SimulationError(
            f"initialisation: connected values still change after "
            f"{self.system.init_max_iterations} sweeps (experiment.init_max_iterations); "
            "is there an algebraic loop without a fixed point?", time=self.system.start_time)

    def _planned_samples(self) -> int:
        return planned_sample_count(self.system)

    def _record(self, k: int, *, time: float | None = None, final: bool = False) -> None:
        """Read the recorded variables after base step `k` and tell the observers.

        An instance stepping every ``M > 1`` base steps is read only at its own communication
        points (``k % M == 0``, and at the end): between them the row repeats the values it
        reported at the last one, the values it holds (and that its connections carry) while
        its macro step runs, as libcosim records them.  Reading it at ``k`` would give its
        values at the end of the macro step that ``k`` lies in, a time still to come.
        """
        row = self._row
        final = final or k >= self.step_count
        for getter, scratch, columns, multiple in self._record_reads:
            if multiple == 1 or final or k % multiple == 0:
                getter()
            row[columns] = scratch
        if time is None:
            time = self.time_at(k)
        for observer in self.observers:
            observer.sampled(k, time, row)

    def _read_held(self, k: int) -> None:
        """At a base step that is no output point: read the slow instances whose communication point it is."""
        for getter, multiple in self._held_reads:
            if k % multiple == 0:
                getter()

    def _end_early(self, k: int, stop: SimulationTerminated) -> None:
        """Base step `k` was the last: an instance ended the run (fmi2Terminated) during it."""
        self.stopped_early = stop
        self.step_index = k + 1
        _log.info("%s", stop)
        # the results include that last step, labelled with the time the instance reached
        self._record(k + 1, time=stop.time, final=True)
        self.finished = True

    def step(self) -> bool:
        """Take one base step; return False when the run has reached its stop time."""
        if not self.initialized:
            raise RuntimeError("initialize() first")
        k = self.step_index
        if k >= self.step_count:
            return False
        try:
            self.algorithm.step(k, self.system.start_time + k * self.system.step_size)
        except SimulationTerminated as stop:
            self._end_early(k, stop)
            return False
        except SimulationError:
            self.failed = True
            raise
        self.step_index = k + 1
        if self.step_index % self.system.output_every == 0 or self.step_index == self.step_count:
            self._record(self.step_index)
        elif self._held_reads:
            self._read_held(self.step_index)
        if self.step_index == self.step_count:
            self.finished = True
        return not self.finished

    def run(self) -> None:
        """Step until the stop time, or until an instance ends the run early.

        Raises SimulationError on an FMU failure, and KeyboardInterrupt (between two base
        steps, never inside an FMU) after SIGINT, or after any other signal that an
        enclosing :class:`DeferredInterrupts` defers.
        """
        if not self.initialized:
            self.initialize()
        # the loop of :meth:`step`, inlined: it runs once per base step
        algorithm_step = self.algorithm.step
        start, h = self.system.start_time, self.system.step_size
        every, count = self.system.output_every, self.step_count
        read_held = self._read_held if self._held_reads else None
        k = self.step_index
        try:
            with DeferredInterrupts() as interrupts:
                pending = interrupts.pending
                while k < count:
                    if pending.signal is not None:
                        interrupts.check()
                    algorithm_step(k, start + k * h)
                    k += 1
                    self.step_index = k
                    if k % every == 0 or k == count:
                        self._record(k)
                    elif read_held is not None:
                        read_held(k)
        except SimulationTerminated as stop:
            self._end_early(k, stop)
            return
        except SimulationError:
            self.failed = True
            raise
        self.finished = True

    def close(self, error: BaseException | None = None) -> None:
        """Tell the observers, terminate and free every instance, delete the extracted FMUs."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._notified_start:
                for observer in self.observers:
                    observer.finished(steps=self.step_index, completed=self.finished, error=error)
        finally:
            for name, slave in reversed(list(self.slaves.items())):
                try:
                    slave.close()
                except Exception as exc:  # freeing must go on for the other instances
                    _log.warning("instance '%s': freeing failed: %s", name, exc)


def planned_sample_count(system: SystemDescription) -> int:
    """Samples a complete run of `system` records: t0, every output interval, and the end."""
    every, count = system.output_every, system.base_step_count
    return 1 + count // every + (1 if count % every else 0)


#: the message our FMUs (fmu_common/fmi_base.py) log when they refuse their parameters
_REFUSAL = re.compile(r"invalid parameters: (?P<rule>.*)$")
_SETTERS = ("fmi2SetReal", "fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString")


def _parameter_refusal(error: FMICallError, spec, source: str | None) -> ParameterError | None:
    """The configuration error behind `error`, when the FMU refused its start values.

    Two cases: our FMUs log ``invalid parameters: NAME...: rule`` when
    fmi2ExitInitializationMode checks them; any FMU can refuse a start value in its
    fmi2SetXXX call.  Anything else (a crash in the model, say) stays a run failure.
    """
    rule = None
    for line in reversed(error.log):
        match = _REFUSAL.search(line)
        if match:
            rule = match.group("rule")
            break
    if rule is None and error.function not in _SETTERS:
        return None
    configured = [name for name, _ in spec.parameters]
    if rule is None:
        names = ", ".join(configured)
        rule = (f"the FMU refused the start values ({names}) with {error.function} "
                f"status {error.status}")
        for line in reversed(error.log):
            if "[ERROR]" in line or "[FATAL]" in line:
                rule += f": {line.split(': ', 1)[-1]}"
                break
    # the key: the configured parameter the rule names first (our FMUs start with it)
    positions = {}
    for name in configured:
        match = re.search(rf"(?<![\w.]){re.escape(name)}(?!\w)", rule)
        if match:
            positions[name] = match.start()
    first = min(positions, key=positions.get) if positions else None
    key = f"instances.{spec.name}.parameters" + (f".{first}" if first else "")
    return ParameterError(f"instance '{spec.name}' refuses its parameters: {rule}",
                          instance=spec.name, function=error.function, source=source, key=key)


def _gather_then(buffer: np.ndarray, indices: np.ndarray, values: np.ndarray,
                 setter: Callable[[], None]) -> Callable[[], None]:
    """values[:] = buffer[indices]; then setter() -- one setReal (or setInteger, ...)."""
    take = np.take

    def fetch() -> None:
        take(buffer, indices, out=values)
        setter()

    return fetch
