"""A small FMI 2.0 co-simulation FMU written in C, built by the tests (needs a C compiler).

``Stair`` behaves as the Modelica Reference-FMUs' Stair does for a master: an Integer
output ``counter`` starts at 1 and goes up by one at every whole second (found by an
internal fixed step of 0.1 s); when it reaches 10 (t = 9 s) ``fmi2DoStep`` returns
fmi2Discard, ``fmi2GetBooleanStatus(fmi2Terminated)`` is then true and
``fmi2GetRealStatus(fmi2LastSuccessfulTime)`` the time reached.  Its log messages go
through the master's callback.

One addition: a fixed parameter ``direction`` of the Enumeration type ``Direction``
(items ``down = -1``, ``hold = 0``, ``up = 1``; start ``up``) is what the counter adds at
each second, so a master's fmi2SetInteger shows in the output.  Like a real FMU, the C code
refuses (fmi2Error, with a logged message) a value that is not an item, or a set after
initialisation; ``fmi2GetInteger`` reads it back.  The FMI 2.0 types come from the
launcher's ``fmi2_types.h``.
"""
from __future__ import annotations

import shutil
import subprocess
import zipfile
from pathlib import Path

#: the folder of fmi2_types.h
_FMI2_HEADERS = Path(__file__).resolve().parents[1] / "fmu_launcher"

STAIR_GUID = "{6b1c3f1e-2a4d-4f51-9c0e-000000005741}"

STAIR_C = r'''
#include <stdlib.h>
#include <string.h>
#include <math.h>
#include <float.h>

#include "fmi2_types.h"  /* the FMI 2.0 types, shared with the launcher and the test host */

#define EXPORT __attribute__((visibility("default")))
#define SOLVER_STEP 0.1

typedef struct {
    fmi2CallbackFunctions cb;
    char name[64];
    double time;
    long solver_steps;
    int counter;
    int direction;      /* the Enumeration Direction: -1, 0 or 1 */
    int initialized;    /* fmi2ExitInitializationMode was called: direction is fixed */
    double next_event;
    int terminated;
} Stair;

EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }
EXPORT const char *fmi2GetVersion(void) { return "2.0"; }
EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) { return fmi2OK; }

EXPORT fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                                     const fmi2CallbackFunctions *functions, fmi2Boolean visible, fmi2Boolean loggingOn) {
    if (type != 1 || strcmp(guid, "GUID") != 0) return NULL;
    Stair *s = calloc(1, sizeof(Stair));
    s->cb = *functions;
    strncpy(s->name, name, sizeof(s->name) - 1);
    s->counter = 1;
    s->direction = 1;
    s->next_event = 1.0;
    return s;
}
EXPORT void fmi2FreeInstance(fmi2Component c) { free(c); }
EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDefined, fmi2Real tol, fmi2Real start,
                                      fmi2Boolean stopDefined, fmi2Real stop) { ((Stair *)c)->time = start; return fmi2OK; }
EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return fmi2OK; }
EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c) { ((Stair *)c)->initialized = 1; return fmi2OK; }
EXPORT fmi2Status fmi2Terminate(fmi2Component c) { return fmi2OK; }
EXPORT fmi2Status fmi2Reset(fmi2Component c) { return fmi2Error; }

EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) { return n ? fmi2Error : fmi2OK; }
EXPORT fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    Stair *s = (Stair *)c;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] == 1) v[i] = s->counter;
        else if (vr[i] == 2) v[i] = s->direction;
        else return fmi2Error;
    }
    return fmi2OK;
}
EXPORT fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) { return n ? fmi2Error : fmi2OK; }
EXPORT fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) { return n ? fmi2Error : fmi2OK; }
EXPORT fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) { return n ? fmi2Error : fmi2OK; }
EXPORT fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    Stair *s = (Stair *)c;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] != 2 || s->initialized) {
            s->cb.logger(s->cb.componentEnvironment, s->name, fmi2Error, "logStatusError",
                         "fmi2SetInteger: value reference %u cannot be set now", (unsigned)vr[i]);
            return fmi2Error;
        }
        if (v[i] < -1 || v[i] > 1) {
            s->cb.logger(s->cb.componentEnvironment, s->name, fmi2Error, "logStatusError",
                         "direction: %d is not an item of Direction", (int)v[i]);
            return fmi2Error;
        }
        s->direction = v[i];
    }
    return fmi2OK;
}
EXPORT fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) { return n ? fmi2Error : fmi2OK; }
EXPORT fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) { return n ? fmi2Error : fmi2OK; }

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { return fmi2Error; }
EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { return fmi2Error; }
EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { return fmi2Error; }
EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) { return fmi2Error; }
EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) { return fmi2Error; }
EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) { return fmi2Error; }
EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
    const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[]) { return fmi2Error; }
EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
    const fmi2Integer order[], const fmi2Real v[]) { return fmi2Error; }
EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
    const fmi2Integer order[], fmi2Real v[]) { return fmi2Error; }

EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    Stair *s = (Stair *)c;
    const double end = t + h;
    const double epsilon = (1.0 + fabs(end)) * DBL_EPSILON;
    if (s->terminated) return fmi2Discard;
    while (s->time + SOLVER_STEP < end + epsilon) {
        s->time = SOLVER_STEP * (double)(++s->solver_steps);
        if (s->time + epsilon >= s->next_event) {
            s->counter += s->direction;
            s->next_event += 1.0;
        }
        if (s->counter >= 10) {
            s->terminated = 1;
            s->cb.logger(s->cb.componentEnvironment, s->name, fmi2OK, "logEvents",
                         "counter reached 10: the simulation is over");
            return fmi2Discard;
        }
    }
    s->time = end;
    return fmi2OK;
}
EXPORT fmi2Status fmi2CancelStep(fmi2Component c) { return fmi2Error; }
EXPORT fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { return fmi2Discard; }
EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    if (k != 2) return fmi2Discard;
    *v = ((Stair *)c)->time;
    return fmi2OK;
}
EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) { return fmi2Discard; }
EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) {
    if (k != 3) return fmi2Discard;
    *v = ((Stair *)c)->terminated;
    return fmi2OK;
}
EXPORT fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) { return fmi2Discard; }
'''.replace('"GUID"', '"' + STAIR_GUID + '"')

STAIR_XML = f'''<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="Stair" guid="{STAIR_GUID}"
    description="counter 1, 2, ... at each second; ends the simulation at t = 9 s"
    generationTool="rnfc-cosim tests (C)" variableNamingConvention="structured" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="Stair" canHandleVariableCommunicationStepSize="true"/>
  <TypeDefinitions>
    <SimpleType name="Direction">
      <Enumeration>
        <Item name="down" value="-1" description="the counter goes down by one a second"/>
        <Item name="hold" value="0" description="the counter holds"/>
        <Item name="up" value="1" description="the counter goes up by one a second"/>
      </Enumeration>
    </SimpleType>
  </TypeDefinitions>
  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.2"/>
  <ModelVariables>
    <ScalarVariable name="counter" valueReference="1" causality="output" variability="discrete" initial="exact">
      <Integer start="1"/>
    </ScalarVariable>
    <ScalarVariable name="direction" valueReference="2" causality="parameter" variability="fixed"
        description="what the counter adds at each second">
      <Enumeration declaredType="Direction" start="1"/>
    </ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="1"/>
    </Outputs>
  </ModelStructure>
</fmiModelDescription>
'''


def c_compiler() -> str | None:
    """The C compiler on PATH (``cc``, ``gcc`` or ``clang``), or None."""
    for name in ("gcc", "cc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def build_stair(directory: Path) -> Path:
    """Compile the Stair FMU into ``directory/Stair.fmu`` (linux64 binary) and return its path."""
    compiler = c_compiler()
    if compiler is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH; .ci/run installs gcc")
    directory.mkdir(parents=True, exist_ok=True)
    source = directory / "stair.c"
    source.write_text(STAIR_C)
    library = directory / "Stair.so"
    subprocess.run([compiler, "-shared", "-fPIC", "-O1", "-fvisibility=hidden", "-I", str(_FMI2_HEADERS),
                    "-o", str(library), str(source), "-lm"], check=True, capture_output=True, text=True)
    fmu = directory / "Stair.fmu"
    with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("modelDescription.xml", STAIR_XML)
        archive.write(library, "binaries/linux64/Stair.so")
    return fmu
