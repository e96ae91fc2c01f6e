"""Stepping algorithms: how the instances step and exchange values in one base step.

An algorithm moves values along connections and steps the instances.  It owns no
files, no time keeping and no printing: the :class:`~cosim.execution.Execution`
computes the time ``t_k = t0 + k h`` of base step ``k`` and calls the algorithm.

Call order (as libcosim's ``algorithm``)::

    algorithm.setup(instances, order)     # once, after initialisation
    algorithm.step(k, t_k)                # for k = 0, 1, ..., K - 1

Each entry of ``instances`` is an :class:`~cosim.execution.InstanceRuntime` with

* ``multiple`` -- it steps at base steps ``k`` with ``k % multiple == 0``;
* ``step_size(k)`` -- the size of the step that starts at base step ``k``
  (``multiple * h``, or shorter for a shortened last step);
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

    def step(self, k: int, time: float) -> None:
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

    def step(self, k: int, time: float) -> None:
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
