"""The launcher's in-process boundary (fmu_launcher/protocol.h, RnfcBoundary): in a Python host the
FMI 2.0 launcher keeps the Real inputs the host sets and the outputs of the last doStep, and takes
the step itself, so that a set/step/get loop costs one call into Python per step (the slave's
`_launcher_do_step`, not pythonfmu's wrapper), and everything the host sees stays what it was: the
same values, statuses and messages as the worker path, which is unchanged (its cache is the
reference for every sequence of calls here), and as pythonfmu's own path (a slave that declines the
boundary) for a refused and a failed step.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import threading
from collections import Counter

import numpy as np
import pytest

from test_fmu_slaves import (CONTROLLER_OUTPUTS, PLANT_OUTPUTS, _free_instances, extracted, make,  # noqa: F401
                             plant_inputs, state_trajectory)

pytestmark = pytest.mark.fmu

#: the outputs a step computes (the last ones are computed when read, in both adapters)
PLANT_STEPPED = PLANT_OUTPUTS[:4]
#: the slave's method the launcher's fmi2DoStep calls (pythonfmu's wrapper calls `do_step`)
STEP = "_launcher_do_step"
#: the slave's method the launcher's fmi2GetReal calls for outputs computed when first read
FILL = "_launcher_fill_outputs"
CONTROLLER_STEPPED = CONTROLLER_OUTPUTS[:10]
STATE_INPUTS = ("q1", "dq1", "q2", "dq2")


def _bundle_faces() -> list[type]:
    """The FMI 2.0 faces (`ProjectSlave`) of the FMU bundles imported in this process."""
    return [module.ProjectSlave for name, module in list(sys.modules.items())
            if name.endswith(".fmi_base") and hasattr(module, "ProjectSlave")]


@pytest.fixture
def python_calls():
    """Start counting the slaves' FMI methods the wrapper calls: {(class name, method): calls}.

    A profile function counts the calls of the faces' methods in every Python thread; the
    classes are left as they are (a patched and restored class made pythonfmu's instantiate
    leak two blocks more per cycle, which test_leaks.py, later in the same process, measures).
    Call the returned function after the instances are made.
    """
    counts: Counter = Counter()

    def start() -> Counter:
        faces = _bundle_faces()
        assert faces, "no FMU bundle is imported in this process"
        methods = {getattr(face, method).__code__: method
                   for face in faces for method in ("get_real", "set_real", "do_step", STEP, FILL)}

        def profile(frame, event, arg):
            if event == "call" and frame.f_code in methods:
                counts[(type(frame.f_locals["self"]).__name__, methods[frame.f_code])] += 1

        threading.setprofile(profile)
        sys.setprofile(profile)
        return counts

    yield start
    sys.setprofile(None)
    threading.setprofile(None)


def _step_plant(instance, k, h=0.005):
    instance.set(dict(zip(("u1", "u2"), plant_inputs(k))))
    instance.fmu.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
    return instance.get(PLANT_STEPPED)


def _step_controller(instance, k, h=0.005):
    instance.set(dict(zip(STATE_INPUTS, state_trajectory(k))))
    instance.fmu.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
    return instance.get(CONTROLLER_STEPPED)


# --------------------------------------------------------------------------- the step path
def test_a_step_costs_one_python_call_per_fmu(extracted, python_calls):
    plant, controller = make(extracted, "PendulumPlant"), make(extracted, "RNFCController")
    plant.initialize()
    controller.initialize()
    counts = python_calls()
    steps = 40
    for k in range(steps):
        _step_plant(plant, k)
        _step_controller(controller, k)
    assert counts == {("PendulumPlant", STEP): steps, ("RNFCController", STEP): steps}, counts
    # what a step does not compute is computed when first read, by the slave, for the launcher's get
    energy = plant.get(["energy"])[0]
    assert counts[("PendulumPlant", FILL)] == 1 and counts[("PendulumPlant", "get_real")] == 0
    assert math.isfinite(energy) and plant.get(["energy"])[0] == energy
    assert counts[("PendulumPlant", FILL)] == 1  # filled once: the second read is served as it stands


def test_the_masters_run_costs_no_python_get_or_set_per_step(built_fmus, python_calls):
    import cosim
    from pathlib import Path

    root = Path(cosim.__file__).resolve().parent.parent
    system = cosim.load_system(root / "experiments" / "paper.toml",
                               fmu_paths={"plant": built_fmus["PendulumPlant"],
                                          "controller": built_fmus["RNFCController"]})
    assert cosim.simulate(system.replace(stop_time=0.01)).completed
    counts = python_calls()
    calls = {}
    for stop_time in (0.05, 0.1):  # 100 and 200 base steps, recorded at the start and the end only
        counts.clear()
        result = cosim.simulate(system.replace(stop_time=stop_time, output_interval=stop_time))
        assert result.completed, result.error
        calls[stop_time] = {key: value for key, value in counts.items() if key[1] != STEP}
        assert counts[("PendulumPlant", STEP)] == round(stop_time / 5e-4)
    assert calls[0.05] == calls[0.1], calls  # none of them per step


# --------------------------------------------------------------------------- the same values as the worker path
def _plant_script(instance) -> list:
    """A sequence of FMI calls on the plant: every value read and every step's outcome."""
    seen = []
    fmu = instance.fmu
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    seen.append(instance.get(PLANT_OUTPUTS))
    instance.set({"q1_0": 0.15, "u1": 0.3})           # a parameter and an input in initialization mode
    seen.append(instance.get(PLANT_OUTPUTS))          # the new start value shows at once
    fmu.exitInitializationMode()
    seen.append(instance.get(PLANT_OUTPUTS))
    for k in range(5):
        seen.append(_step_plant(instance, k))
    instance.set({"u1": 5.0})                         # no direct feedthrough: the outputs stay
    seen.append(instance.get(PLANT_STEPPED))
    state = fmu.getFMUstate()                         # holds the input just set
    for k in range(5, 10):
        seen.append(_step_plant(instance, k))
    fmu.setFMUstate(state)                            # the outputs of the state, not of the last step
    seen.append(instance.get(PLANT_OUTPUTS))
    fmu.doStep(currentCommunicationPoint=0.025, communicationStepSize=0.005)  # with u1 = 5 from the state
    seen.append(instance.get(PLANT_OUTPUTS))
    serialized = fmu.serializeFMUstate(state)
    fmu.freeFMUstate(state)
    for k in range(6, 8):
        seen.append(_step_plant(instance, k))
    restored = fmu.deSerializeFMUstate(serialized)
    fmu.setFMUstate(restored)
    seen.append(instance.get(PLANT_STEPPED))
    fmu.freeFMUstate(restored)
    instance.set({"u2": float("nan")})                # refused at the step: a discard
    try:
        fmu.doStep(currentCommunicationPoint=0.03, communicationStepSize=0.005)
        seen.append("stepped")
    except Exception as exc:  # fmpy raises for a discard
        seen.append(type(exc).__name__)
    seen.append(instance.get(PLANT_OUTPUTS))          # the state before the refused step
    for k in range(6, 9):
        seen.append(_step_plant(instance, k))         # a finite input steps again
    return seen


def _controller_script(instance) -> list:
    seen = []
    fmu = instance.fmu
    fmu.setupExperiment(startTime=0.5)
    fmu.enterInitializationMode()
    instance.set(dict(zip(STATE_INPUTS, (0.2, 0.0, 0.2, 0.0))))
    seen.append(instance.get(CONTROLLER_OUTPUTS))     # the preview of these inputs
    instance.set({"q1": 0.1, "rho": 0.08})
    seen.append(instance.get(CONTROLLER_OUTPUTS))     # ... and of these
    fmu.exitInitializationMode()
    seen.append(instance.get(CONTROLLER_OUTPUTS))
    state = fmu.getFMUstate()
    for k in range(6):
        seen.append(_step_controller(instance, k))
    seen.append(instance.get(CONTROLLER_OUTPUTS))
    fmu.setFMUstate(state)
    seen.append(instance.get(CONTROLLER_OUTPUTS))
    for k in range(3):
        seen.append(_step_controller(instance, k))
    fmu.freeFMUstate(state)
    instance.set({"dq2": float("inf")})
    try:
        fmu.doStep(currentCommunicationPoint=0.515, communicationStepSize=0.005)
        seen.append("stepped")
    except Exception as exc:
        seen.append(type(exc).__name__)
    seen.append(instance.get(CONTROLLER_OUTPUTS))
    seen.append(_step_controller(instance, 3))
    return seen


def _same(a: list, b: list) -> bool:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        if isinstance(x, str) or isinstance(y, str):
            assert x == y
        else:
            np.testing.assert_array_equal(x, y)  # bit for bit (NaN equal to NaN)
    return True


@pytest.mark.parametrize("model, script", [("PendulumPlant", _plant_script),
                                           ("RNFCController", _controller_script)])
def test_every_call_sees_what_the_worker_path_sees(extracted, monkeypatch, python_calls, model, script):
    monkeypatch.setenv("RNFC_FMU_OUT_OF_PROCESS", "1")
    worker = make(extracted, model, name="worker")
    monkeypatch.delenv("RNFC_FMU_OUT_OF_PROCESS")
    in_process = make(extracted, model, name="in-process")
    counts = python_calls()
    expected = script(worker)
    got = script(in_process)
    assert _same(got, expected)
    assert counts[(model, STEP)] > 0, "the in-process instance did not run in this process"
    assert counts[(model, "do_step")] == 0, "a step took pythonfmu's wrapper"
    # the worker's messages (the refused step) reach the host in the same words
    assert [m for m in in_process.messages if m[0] > 0] == [m for m in worker.messages if m[0] > 0]
    assert any("not finite" in text for _, text in in_process.messages)


# --------------------------------------------------------------------------- several instances, other threads
def _plant_alone(extracted, steps, offset=0) -> np.ndarray:
    instance = make(extracted, "PendulumPlant", name=f"alone{offset}")
    instance.initialize({"q1_0": 0.1 + 0.05 * offset})
    rows = [_step_plant(instance, k + offset) for k in range(steps)]
    instance.free()
    return np.array(rows)


def _controller_alone(extracted, steps) -> np.ndarray:
    instance = make(extracted, "RNFCController", name="controller-alone")
    instance.initialize()
    rows = [_step_controller(instance, k) for k in range(steps)]
    instance.free()
    return np.array(rows)


def test_instances_of_the_same_and_of_different_kinds_keep_their_own_values(extracted, python_calls):
    steps = 12
    expected = [_plant_alone(extracted, steps, 0), _plant_alone(extracted, steps, 1), _controller_alone(extracted, steps)]
    plants = [make(extracted, "PendulumPlant", name=f"plant{i}") for i in range(2)]
    controller = make(extracted, "RNFCController", name="controller")
    for i, plant in enumerate(plants):
        plant.initialize({"q1_0": 0.1 + 0.05 * i})
    controller.initialize()
    counts = python_calls()
    rows = [[], [], []]
    for k in range(steps):  # interleaved, each instance with its own inputs
        rows[0].append(_step_plant(plants[0], k))
        rows[2].append(_step_controller(controller, k))
        rows[1].append(_step_plant(plants[1], k + 1))
    for got, want in zip(rows, expected):
        np.testing.assert_array_equal(np.array(got), want)
    assert set(key[1] for key in counts) == {STEP}, counts


def _in_thread(function, *args):
    result, failure = [], []

    def run():
        try:
            result.append(function(*args))
        except BaseException as exc:  # re-raised in the test's thread
            failure.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    if failure:
        raise failure[0]
    return result[0]


def test_an_instance_steps_from_another_thread_and_is_made_in_one(extracted, python_calls):
    steps = 10
    expected = _plant_alone(extracted, steps)
    made_here = make(extracted, "PendulumPlant", name="alone0")
    made_here.initialize({"q1_0": 0.1})
    made_there = _in_thread(make, extracted, "PendulumPlant", "made-in-a-thread")
    made_there.initialize({"q1_0": 0.1})
    counts = python_calls()
    stepped_there = _in_thread(lambda: np.array([_step_plant(made_here, k) for k in range(steps)]))
    stepped_here = np.array([_step_plant(made_there, k) for k in range(steps)])
    np.testing.assert_array_equal(stepped_there, expected)
    np.testing.assert_array_equal(stepped_here, expected)
    assert counts == {("PendulumPlant", STEP): 2 * steps}, counts



def test_a_reset_instance_steps_as_a_new_one_through_the_boundary(extracted, python_calls):
    # pythonfmu's fmi2Reset constructs the slave anew: a boundary left on the old object would set
    # the old one's inputs and read its outputs (a pool's REWIND_RESET run then saw the run before)
    steps = 10
    expected = _plant_alone(extracted, steps)
    plant = make(extracted, "PendulumPlant", name="reset")
    plant.initialize({"q1_0": 0.4, "m0": 0.3})
    first = np.array([_step_plant(plant, k) for k in range(steps)])
    assert not np.array_equal(first, expected)
    plant.fmu.reset()
    plant.initialize({"q1_0": 0.1})
    counts = python_calls()
    again = np.array([_step_plant(plant, k) for k in range(steps)])
    np.testing.assert_array_equal(again, expected)
    assert counts == {("PendulumPlant", STEP): steps}, counts  # the new slave has the boundary


# --------------------------------------------------------------------------- the launcher's step against pythonfmu's
_TWO_PATHS = textwrap.dedent(r"""
    import json, sys
    from fmpy import read_model_description
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                           fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
    import fmpy
    directory, case = sys.argv[1], sys.argv[2]
    description = read_model_description(directory)
    vr = {v.name: v.valueReference for v in description.modelVariables}
    calls = {"do_step": 0, "_launcher_do_step": 0}

    def profile(frame, event, arg):
        if event == "call" and frame.f_code.co_name in calls and "self" in frame.f_locals:
            calls[frame.f_code.co_name] += 1

    def run(name):
        messages = []

        def logger(component, instance, status, category, message):
            messages.append([status, category.decode(), message.decode()])

        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
        slave = FMU2Slave(guid=description.guid, unzipDirectory=directory, modelIdentifier="PendulumPlant",
                          instanceName=name)
        slave.instantiate(callbacks=callbacks, loggingOn=True)
        slave.setupExperiment(startTime=0.25)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        seen = {"before": slave.getRealStatus(2), "steps": []}
        for k in range(6):
            u2 = float("nan") if case == "discard" and k == 3 else 0.1 * k
            slave.setReal([vr["u1"], vr["u2"]], [0.5, u2])
            try:
                slave.doStep(0.25 + 0.01 * k, 0.01)
                status = 0
            except FMICallException as failure:
                status = failure.status
            read = [vr["q1"], vr["dq2"]] + ([vr["energy"]] if case == "fill" else [])
            if status < 3:
                try:
                    values = slave.getReal(read)
                except FMICallException as failure:
                    status, values = failure.status, None
            seen["steps"].append([status, values if status < 3 else None])
            if status >= 3:
                break
            seen["steps"][-1] += [slave.getBooleanStatus(3), slave.getRealStatus(2)]
        inquiries = []
        for call in (lambda: slave.getRealStatus(0), lambda: slave.getBooleanStatus(0)):
            try:
                call()
                inquiries.append(0)
            except FMICallException as failure:
                inquiries.append(failure.status)
        seen["inquiries"] = inquiries if status < 3 else None
        if status < 3:  # pythonfmu keeps both answers across a reset (a new slave object, one wrapper)
            slave.terminate()
            slave.reset()
            seen["after_reset"] = [slave.getBooleanStatus(3), slave.getRealStatus(2)]
        slave.freeInstance()
        seen["messages"] = messages
        return seen

    sys.setprofile(profile)
    seen = {"boundary": run("p")}  # also imports the bundle: its classes can be patched below
    stepped = dict(calls)
    faces = [m for n, m in sys.modules.items() if n.endswith(".fmi_base") and hasattr(m, "ProjectSlave")]
    plants = [m for n, m in sys.modules.items() if n.endswith(".pendulum_plant")]
    assert len(faces) == 1 and len(plants) == 1, (faces, plants)
    faces[0].ProjectSlave._offer_self_to_launcher = lambda self: None  # pythonfmu's path from here on
    seen["pythonfmu"] = run("p")
    seen["calls"] = [stepped, {k: calls[k] - stepped[k] for k in calls}]
    if case in ("raise", "fill"):  # five more failures: pythonfmu releases the objects that the slave compensates
        for n in range(5):
            faces[0].ProjectSlave._offer_self_to_launcher = faces[0].SlaveCore._offer_self_to_launcher
            run(f"again{n}")
        import gc
        gc.collect()
    print("RESULT " + json.dumps(seen))
""")


_RAISING = {
    "raise": """

        def _raising_step(self, current_time, step_size, _step=PendulumPlant._do_step):
            if current_time > self._start_time + 0.025:
                raise RuntimeError("a model error inside the step")
            return _step(self, current_time, step_size)


        PendulumPlant._do_step = _raising_step
        """,
    "fill": """

        def _raising_energy(self, outputs, _fill=PendulumPlant._fill_derived_outputs):
            if self._time > self._start_time + 0.025:
                raise RuntimeError("a model error computing the energy")
            return _fill(self, outputs)


        PendulumPlant._fill_derived_outputs = _raising_energy
        """,
}


def _patch_plant_to_raise(directory, case: str) -> None:
    """Make the bundled plant adapter raise at its fourth step, in the step or in the energy computed
    when read (the test's copy of the FMU only)."""
    from pathlib import Path

    adapter = next(Path(directory, "resources").glob("*/pendulum_plant.py"))
    adapter.write_text(adapter.read_text() + textwrap.dedent(_RAISING[case]))
    for cached in Path(directory, "resources").glob("*/__pycache__/pendulum_plant.*.pyc"):
        cached.unlink()


@pytest.mark.parametrize("case", ["discard", "raise", "fill"])
def test_the_launchers_step_answers_as_pythonfmus_own(extracted, tmp_path, case):
    """A refused step (a NaN input), a step that raises and an output computed when read that raises,
    through the launcher's step and get and through pythonfmu's (a slave that declines the
    boundary): the same statuses, values, status inquiries and messages, in the same order.
    pythonfmu makes an exception fmi2Fatal; the five further failures in one process check that the
    references it releases stay balanced."""
    import shutil

    directory = tmp_path / "plant"
    shutil.copytree(extracted["PendulumPlant"][1], directory)
    if case != "discard":
        _patch_plant_to_raise(directory, case)
    script = tmp_path / "two_paths.py"
    script.write_text(_TWO_PATHS)
    env = {k: v for k, v in os.environ.items() if k != "RNFC_FMU_OUT_OF_PROCESS"}
    completed = subprocess.run([sys.executable, str(script), str(directory), case], capture_output=True,
                               text=True, timeout=300, env=env)
    assert completed.returncode == 0, completed.stderr[-4000:]
    seen = json.loads(completed.stdout.split("RESULT ", 1)[1])
    boundary, pythonfmu = seen["boundary"], seen["pythonfmu"]
    # the first run stepped through the launcher only; in the second every step came through pythonfmu's
    # wrapper (`do_step`, which runs the step's body, `_launcher_do_step`, once per call)
    stepped_here, stepped_there = seen["calls"]
    assert stepped_here["do_step"] == (1 if case == "raise" else 0) and stepped_here["_launcher_do_step"] >= 4, seen
    assert stepped_there["_launcher_do_step"] == stepped_there["do_step"] >= 4, seen
    assert boundary == pythonfmu
    assert math.isnan(boundary["before"])  # pythonfmu's answer before a step
    statuses = [step[0] for step in boundary["steps"]]
    texts = [m[2] for m in boundary["messages"]]
    if case == "discard":
        assert statuses == [0, 0, 0, 2, 0, 0]
        assert [step[2:] for step in boundary["steps"][2:5]] == [[False, 0.28], [True, 0.28], [True, 0.30]]
        assert any("u2" in text and "not finite" in text for text in texts), texts
        assert boundary["inquiries"] == [2, 2]
        assert boundary["after_reset"] == [True, pytest.approx(0.31, abs=1e-15)]  # the last step's end
    else:
        assert statuses == [0, 0, 0, 4]
        what = "inside the step" if case == "raise" else "computing the energy"
        assert any(f"RuntimeError: a model error {what}" in text for text in texts), texts
        assert any(m[0] == 4 for m in boundary["messages"]), boundary["messages"]


def test_the_launchers_step_method_keeps_a_failure_for_pythonfmus_do_step():
    """`_launcher_do_step` (source tree, no FMI binary): a bool for a step that returned, whatever it
    returned (None is a refused step, as pythonfmu reads it); None for a step that raised, whose
    exception the next `do_step` raises, once (the FMI boundary turns it into FMUCallFailed)."""
    from plant_fmu.pendulum_plant import PendulumPlant

    plant = PendulumPlant(instance_name="plant", resources=None)
    plant.setup_experiment(0.0)
    plant.enter_initialization_mode()
    plant.exit_initialization_mode()
    assert plant._launcher_do_step(0.0, 0.01) is True
    plant._do_step = lambda t, h: None
    assert plant._launcher_do_step(0.01, 0.01) is False

    def failing(t, h):
        raise RuntimeError("a model error")

    plant._do_step = failing
    assert plant._launcher_do_step(0.01, 0.01) is None
    assert isinstance(plant._step_failure, RuntimeError)
    plant._do_step = lambda t, h: True
    with pytest.raises(Exception, match="fmi2DoStep failed: a model error"):
        plant.do_step(0.01, 0.01)
    assert plant._step_failure is None
    assert plant.do_step(0.01, 0.01) is True  # raised once: the next step is the model's own
