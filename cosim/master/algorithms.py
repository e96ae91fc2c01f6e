"""Stepping algorithms: how the instances step and exchange values in one base step.

An algorithm moves values along connections and steps the instances.  It owns no
files, no time keeping and no printing: the :class:`~cosim.master.execution.Execution`
computes the time ``t_k = t0 + k h`` of base step ``k`` and calls the algorithm.

Call order (as libcosim's ``algorithm``)::

    algorithm.setup(instances, order)     # once, after initialisation
    algorithm.step(k, t_k)                # for k = 0, 1, ..., K - 1

Each entry of ``instances`` is an :class:`~cosim.master.execution.InstanceRuntime` with

* ``multiple`` -- it steps at base steps ``k`` with ``k % multiple == 0``;
* ``step_size(k)`` -- the size of the step that starts at base step ``k``
  (``multiple * h``, or shorter for a shortened last step);
* ``final_step_start`` -- the base step at which its last step starts;
* ``fetch()`` -- set its connected inputs from the exchange buffer (None: no inputs);
* ``publish()`` -- read its connected outputs into the exchange buffer (None: none);
* ``do_step(t, step_size)``.

Inputs are held between exchanges (zero-order hold): an instance's inputs change
only when it fetches.
"""
from __future__ import annotations

from typing import Sequence

__all__ = ["Algorithm", "JacobiAlgorithm", "GaussSeidelAlgorithm", "make_algorithm"]


class Algorithm:
    """Base class; see the module docstring for the call order."""

    name = "abstract"

    def __init__(self):
        self._instances: tuple = ()
        self._order: tuple = ()

    def setup(self, instances: Sequence, order: Sequence) -> None:
        """Take the instances (configuration order) and the stepping order (same objects)."""
        self._instances = tuple(instances)
        self._order = tuple(order)
        # Fast path for single-rate systems: while every step has its regular size, a base
        # step is a fixed sequence of bound calls (no modulo, no per-step lists).
        self._single_rate = all(rt.multiple == 1 for rt in self._instances)
        self._regular_until = min((rt.final_step_start for rt in self._instances), default=0)
        self._prepare_fast_path()

    def _prepare_fast_path(self) -> None:
        pass

    def step(self, k: int, time: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


class JacobiAlgorithm(Algorithm):
    """Every instance that steps at base step k uses the values exchanged before the step.

    1. every instance with ``k % multiple == 0`` sets its inputs from the buffer;
    2. they all step from ``t_k``;
    3. every instance with ``(k + 1) % multiple == 0`` publishes its outputs, so a slow
       instance's outputs become visible when its macro step ends (as in libcosim).
    """

    name = "jacobi"

    def _prepare_fast_path(self) -> None:
        self._fetches = tuple(rt.fetch for rt in self._instances if rt.fetch is not None)
        self._steppers = tuple((rt.do_step, rt.step_size(0)) for rt in self._instances)
        self._publishes = tuple(rt.publish for rt in self._instances if rt.publish is not None)

    def step(self, k: int, time: float) -> None:
        if self._single_rate and k < self._regular_until:
            for fetch in self._fetches:
                fetch()
            for do_step, step_size in self._steppers:
                do_step(time, step_size)
            for publish in self._publishes:
                publish()
            return
        stepping = [rt for rt in self._instances if k % rt.multiple == 0]
        for rt in stepping:
            if rt.fetch is not None:
                rt.fetch()
        for rt in stepping:
            rt.do_step(time, rt.step_size(k))
        after = k + 1
        for rt in self._instances:
            if rt.publish is not None and after % rt.multiple == 0:
                rt.publish()


class GaussSeidelAlgorithm(Algorithm):
    """Instances step one after the other, each using the outputs just computed.

    In the stepping order, each instance with ``k % multiple == 0`` sets its inputs from
    the buffer, steps from ``t_k``, and publishes its outputs at once.
    """

    name = "gauss-seidel"

    def _prepare_fast_path(self) -> None:
        self._sequence = tuple((rt.fetch, rt.do_step, rt.step_size(0), rt.publish) for rt in self._order)

    def step(self, k: int, time: float) -> None:
        if self._single_rate and k < self._regular_until:
            for fetch, do_step, step_size, publish in self._sequence:
                if fetch is not None:
                    fetch()
                do_step(time, step_size)
                if publish is not None:
                    publish()
            return
        for rt in self._order:
            if k % rt.multiple == 0:
                if rt.fetch is not None:
                    rt.fetch()
                rt.do_step(time, rt.step_size(k))
                if rt.publish is not None:
                    rt.publish()


def make_algorithm(name: str) -> Algorithm:
    """The algorithm called `name` (``jacobi`` or ``gauss-seidel``)."""
    if name == "jacobi":
        return JacobiAlgorithm()
    if name == "gauss-seidel":
        return GaussSeidelAlgorithm()
    raise ValueError(f"algorithm: unknown algorithm '{name}'; use 'jacobi' or 'gauss-seidel'")
