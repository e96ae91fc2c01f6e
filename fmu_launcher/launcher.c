/* The FMU's linux binary: the FMI 2.0 (or, built with -DRNFC_FMI_VERSION=3, the FMI 3.0) co-simulation API, forwarded in-process to pythonfmu (pythonfmu3) in a Python host, else to a Python worker process. */
/*
 * One file, two builds. cosim.fmus.build compiles it once per FMI version: the FMI 2.0 build
 * exports the fmi2 functions; the FMI 3.0 build (RNFC_FMI_VERSION=3) exports the fmi3 functions,
 * which forward to pythonfmu3's wrapper in process and, in the worker path, run the same internal
 * fmi2-shaped calls over the same protocol and worker (fmu_launcher/worker.py): fmi3Status and
 * fmi2Status have the same values, Float64 is Real and Int32 is Integer. The FMI 3.0 build's
 * worker path passes fmi3EnterInitializationMode's startTime to the model; in process it sets it
 * through the private value reference RNFC_START_TIME_VR (pythonfmu3 0.3.4 drops it).
 */
/*
 * Two paths, chosen per instance in fmi2Instantiate:
 *
 * - In a Python host (the process exports Py_IsInitialized and it returns true) that can
 *   import numpy and scipy (pythonfmu itself is bundled in the FMU's resources), every call
 *   goes to pythonfmu's own wrapper library, shipped next to this file as
 *   <modelIdentifier>_pythonfmu.so: the FMU runs in the host's interpreter, exactly as a plain
 *   pythonfmu FMU does. The FMI 2.0 build serves fmi2SetReal of inputs and fmi2GetReal of
 *   computed outputs itself ("the in-process boundary" below), so a step calls Python once.
 * - Otherwise libpython is never loaded into the host. Each instance starts a worker process
 *   (a Python interpreter running resources/rnfc_fmu_worker.py, which runs this FMU's bundled
 *   slave class) and talks to it over a Unix socket pair with the protocol of protocol.h.
 *   fmi2SetReal of inputs is buffered and travels with the next request, and doStep's reply
 *   carries the outputs the host read after the previous step, so a set/step/get loop costs
 *   one round trip per step.
 *
 * The interpreter is the first line of resources/worker-python.txt (written by the build), or
 * the environment variable RNFC_FMU_PYTHON; both must be absolute paths. It starts with -E, so the
 * host's PYTHONHOME, PYTHONPATH and the like (set by tools that embed a Python of their own) do
 * not reach it. RNFC_FMU_TIMEOUT (seconds, default 60) bounds each call: sending the request and
 * waiting for the reply. RNFC_FMU_OUT_OF_PROCESS=1 selects the worker even in a Python host.
 *
 * In both paths the host's logger gets the messages through this file's logger, which passes the
 * text verbatim (every '%' doubled: the logger's message is a printf format) and filters them the
 * same way (message_passes). fmi2FreeInstance frees the FMU states the host has not freed.
 *
 * The worker ends at the end of file on its socket: when the instance is freed, or when the host
 * exits or dies (the kernel closes the host's end). PR_SET_PDEATHSIG is not used: it fires when
 * the *thread* that forked exits, and hosts that instantiate from a thread pool would lose their
 * workers. The sockets are close-on-exec and each worker closes every other descriptor; a host
 * that forks (no exec) gives its child a copy of the socket, so freeing an instance shuts the
 * connection down (shutdown) rather than only closing this process's descriptor. A worker that
 * ends or stops answering makes the call return fmi2Error with a logged message, never a signal
 * in the host (MSG_NOSIGNAL).
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <math.h>
#include <poll.h>
#include <pthread.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/syscall.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "fmi2_types.h"
#include "protocol.h"

#ifndef RNFC_FMI_VERSION
#define RNFC_FMI_VERSION 2
#endif

#define EXPORT __attribute__((visibility("default")))

#if RNFC_FMI_VERSION == 3
#include "fmi3_types.h"
/* the fmi2 functions are the FMI 3.0 build's internal worker-path calls, not its API */
#define API2 static __attribute__((unused))
#define WRAPPER_SUFFIX "_pythonfmu3.so"
/* fmu_common/fmi3_base.py: fmi3SetFloat64 of this value reference sets the start time */
#define RNFC_START_TIME_VR 0xFFFFFFFFu
#else
#define API2 EXPORT
#define WRAPPER_SUFFIX "_pythonfmu.so"
#endif

#define INSTANCE_MAGIC 0x524e4643u /* "RNFC" */
#define STATE_MAGIC 0x53544154u    /* "STAT" */
#define DEFAULT_TIMEOUT_S 60.0
#define WORKER_SCRIPT "rnfc_fmu_worker.py"
#define PYTHON_FILE "worker-python.txt"
#define STDERR_KEPT 4096

extern char **environ;

/* ------------------------------------------------------------------ the in-process library */

#define FORWARDED_FUNCTIONS(X)                                                                      \
    X(fmi2Component, fmi2Instantiate, (fmi2String, fmi2Type, fmi2String, fmi2String,               \
                                       const fmi2CallbackFunctions *, fmi2Boolean, fmi2Boolean))     \
    X(void, fmi2FreeInstance, (fmi2Component))                                                      \
    X(fmi2Status, fmi2SetDebugLogging, (fmi2Component, fmi2Boolean, size_t, const fmi2String[]))   \
    X(fmi2Status, fmi2SetupExperiment, (fmi2Component, fmi2Boolean, fmi2Real, fmi2Real, fmi2Boolean, \
                                        fmi2Real))                                                  \
    X(fmi2Status, fmi2EnterInitializationMode, (fmi2Component))                                     \
    X(fmi2Status, fmi2ExitInitializationMode, (fmi2Component))                                      \
    X(fmi2Status, fmi2Terminate, (fmi2Component))                                                   \
    X(fmi2Status, fmi2Reset, (fmi2Component))                                                       \
    X(fmi2Status, fmi2GetReal, (fmi2Component, const fmi2ValueReference[], size_t, fmi2Real[]))    \
    X(fmi2Status, fmi2GetInteger, (fmi2Component, const fmi2ValueReference[], size_t, fmi2Integer[])) \
    X(fmi2Status, fmi2GetBoolean, (fmi2Component, const fmi2ValueReference[], size_t, fmi2Boolean[])) \
    X(fmi2Status, fmi2GetString, (fmi2Component, const fmi2ValueReference[], size_t, fmi2String[])) \
    X(fmi2Status, fmi2SetReal, (fmi2Component, const fmi2ValueReference[], size_t, const fmi2Real[])) \
    X(fmi2Status, fmi2SetInteger, (fmi2Component, const fmi2ValueReference[], size_t,               \
                                   const fmi2Integer[]))                                            \
    X(fmi2Status, fmi2SetBoolean, (fmi2Component, const fmi2ValueReference[], size_t,               \
                                   const fmi2Boolean[]))                                            \
    X(fmi2Status, fmi2SetString, (fmi2Component, const fmi2ValueReference[], size_t, const fmi2String[])) \
    X(fmi2Status, fmi2GetFMUstate, (fmi2Component, fmi2FMUstate *))                                 \
    X(fmi2Status, fmi2SetFMUstate, (fmi2Component, fmi2FMUstate))                                   \
    X(fmi2Status, fmi2FreeFMUstate, (fmi2Component, fmi2FMUstate *))                                \
    X(fmi2Status, fmi2SerializedFMUstateSize, (fmi2Component, fmi2FMUstate, size_t *))              \
    X(fmi2Status, fmi2SerializeFMUstate, (fmi2Component, fmi2FMUstate, fmi2Byte[], size_t))         \
    X(fmi2Status, fmi2DeSerializeFMUstate, (fmi2Component, const fmi2Byte[], size_t, fmi2FMUstate *)) \
    X(fmi2Status, fmi2GetDirectionalDerivative, (fmi2Component, const fmi2ValueReference[], size_t, \
                                                 const fmi2ValueReference[], size_t, const fmi2Real[], \
                                                 fmi2Real[]))                                       \
    X(fmi2Status, fmi2SetRealInputDerivatives, (fmi2Component, const fmi2ValueReference[], size_t,  \
                                                const fmi2Integer[], const fmi2Real[]))             \
    X(fmi2Status, fmi2GetRealOutputDerivatives, (fmi2Component, const fmi2ValueReference[], size_t, \
                                                 const fmi2Integer[], fmi2Real[]))                  \
    X(fmi2Status, fmi2DoStep, (fmi2Component, fmi2Real, fmi2Real, fmi2Boolean))                     \
    X(fmi2Status, fmi2CancelStep, (fmi2Component))                                                  \
    X(fmi2Status, fmi2GetStatus, (fmi2Component, const fmi2StatusKind, fmi2Status *))               \
    X(fmi2Status, fmi2GetRealStatus, (fmi2Component, const fmi2StatusKind, fmi2Real *))             \
    X(fmi2Status, fmi2GetIntegerStatus, (fmi2Component, const fmi2StatusKind, fmi2Integer *))       \
    X(fmi2Status, fmi2GetBooleanStatus, (fmi2Component, const fmi2StatusKind, fmi2Boolean *))       \
    X(fmi2Status, fmi2GetStringStatus, (fmi2Component, const fmi2StatusKind, fmi2String *))

#if RNFC_FMI_VERSION == 3
#define FORWARDED_FUNCTIONS3(X)                                                                      \
    X(fmi3Instance, fmi3InstantiateCoSimulation, (fmi3String, fmi3String, fmi3String, fmi3Boolean, fmi3Boolean, \
                                                  fmi3Boolean, fmi3Boolean, const fmi3ValueReference[], size_t, \
                                                  fmi3InstanceEnvironment, fmi3LogMessageCallback,          \
                                                  fmi3IntermediateUpdateCallback))                          \
    X(void, fmi3FreeInstance, (fmi3Instance))                                                        \
    X(fmi3Status, fmi3EnterInitializationMode, (fmi3Instance, fmi3Boolean, fmi3Float64, fmi3Float64, fmi3Boolean, \
                                                fmi3Float64))                                        \
    X(fmi3Status, fmi3ExitInitializationMode, (fmi3Instance))                                        \
    X(fmi3Status, fmi3Terminate, (fmi3Instance))                                                     \
    X(fmi3Status, fmi3Reset, (fmi3Instance))                                                         \
    X(fmi3Status, fmi3GetFloat64, (fmi3Instance, const fmi3ValueReference[], size_t, fmi3Float64[], size_t)) \
    X(fmi3Status, fmi3SetFloat64, (fmi3Instance, const fmi3ValueReference[], size_t, const fmi3Float64[], size_t)) \
    X(fmi3Status, fmi3GetInt32, (fmi3Instance, const fmi3ValueReference[], size_t, fmi3Int32[], size_t)) \
    X(fmi3Status, fmi3SetInt32, (fmi3Instance, const fmi3ValueReference[], size_t, const fmi3Int32[], size_t)) \
    X(fmi3Status, fmi3GetBoolean, (fmi3Instance, const fmi3ValueReference[], size_t, fmi3Boolean[], size_t)) \
    X(fmi3Status, fmi3SetBoolean, (fmi3Instance, const fmi3ValueReference[], size_t, const fmi3Boolean[], size_t)) \
    X(fmi3Status, fmi3GetString, (fmi3Instance, const fmi3ValueReference[], size_t, fmi3String[], size_t)) \
    X(fmi3Status, fmi3SetString, (fmi3Instance, const fmi3ValueReference[], size_t, const fmi3String[], size_t)) \
    X(fmi3Status, fmi3GetFMUState, (fmi3Instance, fmi3FMUState *))                                   \
    X(fmi3Status, fmi3SetFMUState, (fmi3Instance, fmi3FMUState))                                     \
    X(fmi3Status, fmi3FreeFMUState, (fmi3Instance, fmi3FMUState *))                                  \
    X(fmi3Status, fmi3SerializedFMUStateSize, (fmi3Instance, fmi3FMUState, size_t *))                \
    X(fmi3Status, fmi3SerializeFMUState, (fmi3Instance, fmi3FMUState, fmi3Byte[], size_t))           \
    X(fmi3Status, fmi3DeserializeFMUState, (fmi3Instance, const fmi3Byte[], size_t, fmi3FMUState *)) \
    X(fmi3Status, fmi3DoStep, (fmi3Instance, fmi3Float64, fmi3Float64, fmi3Boolean, fmi3Boolean *, fmi3Boolean *, \
                               fmi3Boolean *, fmi3Float64 *))
#define FORWARDED FORWARDED_FUNCTIONS3
#else
#define FORWARDED FORWARDED_FUNCTIONS
#endif

#define DECLARE_POINTER(ret, name, args) ret(*name) args;
static struct {
    FORWARDED_FUNCTIONS(DECLARE_POINTER) /* FMI 3.0 build: never set, never called */
#if RNFC_FMI_VERSION == 3
    FORWARDED_FUNCTIONS3(DECLARE_POINTER)
#endif
    void (*finalizePythonInterpreter)(void);
} inner;
#undef DECLARE_POINTER

static pthread_mutex_t inner_lock = PTHREAD_MUTEX_INITIALIZER;
static void *inner_handle; /* never closed: pythonfmu's library must not be unloaded under Python */

/* ------------------------------------------------------------------ instances */

typedef enum { MODE_FORWARD = 1, MODE_WORKER = 2 } Mode;

typedef struct {
    unsigned char *data;
    size_t length, capacity;
    int failed; /* an append did not fit in memory: the buffer is short of what was put */
} Buffer;

typedef struct Instance {
    uint32_t magic;
    Mode mode;
    fmi2Component inner; /* MODE_FORWARD: pythonfmu's instance */
    char *name;
    fmi2CallbackFunctions callbacks;         /* the host's */
    fmi2CallbackFunctions forward_callbacks; /* MODE_FORWARD: pythonfmu's, with forward_logger */
#if RNFC_FMI_VERSION == 3
    fmi3InstanceEnvironment environment;     /* the host's */
    fmi3LogMessageCallback log3;             /* the host's logger (FMI 3.0: not a printf format) */
#endif
    pid_t owner;                             /* the process that instantiated (a host may fork) */
    int logging_on;
    char **categories; /* fmi2SetDebugLogging's; none: every category */
    size_t category_count;
    void **states; /* the FMU states given to the host and not freed yet (freed with the instance) */
    size_t state_count, state_capacity;

    /* MODE_WORKER */
    pid_t pid;
    int socket;
    int broken; /* the worker died or stopped answering: every later call fails */
    int terminated; /* a doStep was discarded: fmi2Terminated is true from then on (as in pythonfmu) */
    double timeout;
    uint32_t vr_count;
    unsigned char *vr_kind;
    double *pending_value;   /* buffered inputs, by value reference */
    uint32_t *pending_stamp; /* == pending_epoch: vr is in pending_list */
    uint32_t *pending_list, pending_count, pending_epoch;
    double *cached_value;    /* outputs returned with the last doStep */
    uint32_t *cached_stamp;  /* == cache_epoch: cached_value[vr] is current */
    uint32_t cache_epoch;
    uint32_t *asked_stamp;   /* == asked_epoch: vr is in asked_list */
    uint32_t *asked_list, asked_count, asked_epoch;
    uint32_t *prefetch_list, prefetch_count; /* outputs doStep asks for */

    /* MODE_FORWARD with the in-process boundary (protocol.h): vr_kind and the pending_* tables
       above buffer the inputs as in MODE_WORKER */
    RnfcBoundary *boundary; /* NULL: every call is forwarded as it comes */
    void *slave;             /* the slave object (a reference of ours) */
    uint32_t *output_slot;
    void **input_attribute;  /* per value reference: the slave's attribute of a Real input (str) */
    double *pending_ordered; /* pending_value[pending_list[i]], in the order they were first set */
    double last_successful_time;
    int stepped_here; /* MODE_FORWARD: step_in_process took a step: the status inquiries are answered here */
    Buffer out, in;
    unsigned char ahead[4096]; /* bytes received, not yet consumed: ahead[ahead_start, ahead_end) */
    size_t ahead_start, ahead_end;
} Instance;

typedef struct {
    uint32_t magic;
    uint32_t id;              /* the worker's handle */
    Instance *owner;
    unsigned char *serialized; /* cached between SerializedFMUstateSize and SerializeFMUstate */
    size_t serialized_length;
} WorkerState;

/* ------------------------------------------------------------------ logging */

/*
 * Which messages reach the host's logger, in both paths. A message about a status other than OK
 * (warning, discard, error, fatal) always does: it is the reason for what the call returned.
 * Messages of status OK do only with debug logging on (loggingOn, fmi2SetDebugLogging) and, when
 * fmi2SetDebugLogging named categories, only in those. (pythonfmu's own wrapper applies the
 * second rule to every message, so that with loggingOn false a discard or an error came with no
 * reason; here pythonfmu is always instantiated with logging on, and this function filters.)
 */
static int message_passes(const Instance *instance, fmi2Status status, const char *category) {
    if (status != fmi2OK) return 1;
    if (instance == NULL) return 0;
    if (!instance->logging_on) return 0;
    if (instance->category_count == 0) return 1;
    for (size_t i = 0; i < instance->category_count; ++i)
        if (strcmp(instance->categories[i], category != NULL ? category : "") == 0) return 1;
    return 0;
}

static void log_message(Instance *instance, fmi2Status status, const char *category, const char *message) {
    if (category == NULL) category = "";
    if (!message_passes(instance, status, category)) return;
    /* the logger's message is a printf format: double every '%' */
    size_t length = strlen(message), extra = 0;
    for (size_t i = 0; i < length; ++i) extra += message[i] == '%';
    char *escaped = malloc(length + extra + 1);
    if (escaped == NULL) return;
    char *p = escaped;
    for (size_t i = 0; i < length; ++i) {
        *p++ = message[i];
        if (message[i] == '%') *p++ = '%';
    }
    *p = '\0';
    const char *name = instance != NULL && instance->name != NULL ? instance->name : "?";
#if RNFC_FMI_VERSION == 3
    if (instance != NULL && instance->log3 != NULL) {
        instance->log3(instance->environment, (fmi3Status)status, category, message); /* verbatim */
        free(escaped);
        return;
    }
#endif
    if (instance != NULL && instance->callbacks.logger != NULL)
        instance->callbacks.logger(instance->callbacks.componentEnvironment, name, status, category, escaped);
    else
        fprintf(stderr, "[%s] %s: %s\n", name, category, message);
    free(escaped);
}

__attribute__((format(printf, 3, 4)))
static void logf_(Instance *instance, fmi2Status status, const char *format, ...) {
    char text[4096 + STDERR_KEPT];
    va_list args;
    va_start(args, format);
    vsnprintf(text, sizeof text, format, args);
    va_end(args);
    const char *category = status >= fmi2Fatal ? "logStatusFatal"
                         : status == fmi2Error ? "logStatusError"
                         : status == fmi2Discard ? "logStatusDiscard"
                         : status == fmi2Warning ? "logStatusWarning" : "logAll";
    log_message(instance, status, category, text);
}

/*
 * MODE_FORWARD: the logger pythonfmu gets. pythonfmu 0.7.0 passes the model's message as the
 * format, with no arguments (its Fmi2Logger::debugLog), so the text is taken verbatim; passed on
 * to the host as is, a "100%s" in an exception's text read an argument that is not there.
 */
static __attribute__((unused)) void forward_logger(fmi2ComponentEnvironment environment, fmi2String name,
                                                   fmi2Status status, fmi2String category, fmi2String message, ...) {
    (void)name;
    log_message((Instance *)environment, status, category, message != NULL ? message : "");
}

#if RNFC_FMI_VERSION == 3
/* MODE_FORWARD, FMI 3.0: the logger pythonfmu3 gets (its environment is our instance) */
static void forward_logger3(fmi3InstanceEnvironment environment, fmi3Status status, fmi3String category,
                            fmi3String message) {
    log_message((Instance *)environment, (fmi2Status)status, category, message != NULL ? message : "");
}
#endif

/* ------------------------------------------------------------------ paths */

static const char *own_library_path(void) {
    Dl_info info;
    if (dladdr((void *)&own_library_path, &info) == 0 || info.dli_fname == NULL) return NULL;
    return info.dli_fname;
}

static int hex_digit(char c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/*
 * A percent escape of `uri` that no path can hold, described in `problem` (NULL: none): one that
 * is not '%' and two hex digits (RFC 3986, 2.1), or %00, which would end the path early.
 */
static const char *bad_escape(const char *uri, char *problem, size_t size) {
    for (const char *p = uri; p != NULL && *p; ++p) {
        if (*p != '%') continue;
        if (hex_digit(p[1]) < 0 || hex_digit(p[2]) < 0) {
            snprintf(problem, size, "has a malformed percent escape at \"%.3s\" (an escape is '%%' and two hex digits)",
                     p);
            return problem;
        }
        if (hex_digit(p[1]) == 0 && hex_digit(p[2]) == 0) {
            snprintf(problem, size, "has the escape %%00 (a NUL byte), which no path can hold");
            return problem;
        }
        p += 2;
    }
    return NULL;
}

/* fmuResourceLocation (a file URI, escapes checked by bad_escape) -> a path; NULL for other schemes */
static char *path_from_uri(const char *uri) {
    if (uri == NULL || strncmp(uri, "file:", 5) != 0) return NULL;
    const char *p = uri + 5;
    if (strncmp(p, "///", 3) == 0) p += 2;
    else if (strncmp(p, "//localhost/", 12) == 0) p += 11;
    else if (strncmp(p, "//", 2) == 0) return NULL; /* another host */
    char *path = malloc(strlen(p) + 1), *q = path;
    if (path == NULL) return NULL;
    for (; *p; ++p) {
        if (p[0] == '%' && hex_digit(p[1]) >= 0 && hex_digit(p[2]) >= 0) {
            *q++ = (char)(16 * hex_digit(p[1]) + hex_digit(p[2]));
            p += 2;
        } else {
            *q++ = *p;
        }
    }
    while (q > path + 1 && q[-1] == '/') --q;
    *q = '\0';
    return path;
}

static char *resources_path(const char *uri) {
    char *path = path_from_uri(uri);
    if (path != NULL) return path;
#if RNFC_FMI_VERSION == 3
    /* FMI 3.0's resourcePath is a path (ending in '/'), not a URI */
    if (uri != NULL && uri[0] == '/') {
        path = strdup(uri);
        if (path == NULL) return NULL;
        size_t length = strlen(path);
        while (length > 1 && path[length - 1] == '/') path[--length] = '\0';
        return path;
    }
#endif
    /* no usable URI: <fmu>/binaries/linux64/<id>.so -> <fmu>/resources */
    const char *self = own_library_path();
    if (self == NULL) return NULL;
    char buffer[PATH_MAX];
    snprintf(buffer, sizeof buffer, "%s", self);
    for (int i = 0; i < 3; ++i) {
        char *slash = strrchr(buffer, '/');
        if (slash == NULL) return NULL;
        *slash = '\0';
    }
    size_t length = strlen(buffer) + sizeof "/resources";
    path = malloc(length);
    if (path != NULL) snprintf(path, length, "%s/resources", buffer);
    return path;
}

/* ------------------------------------------------------------------ the Python-host check */

typedef int (*IntFunction)(void);

/* 0: not a Python host; 1: a Python host that cannot import `missing`; 2: a Python host that can run the model */
static int python_host(char *missing, size_t missing_size) {
    IntFunction is_initialized = (IntFunction)dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    if (is_initialized == NULL || !is_initialized()) return 0;
    int (*ensure)(void) = (int (*)(void))dlsym(RTLD_DEFAULT, "PyGILState_Ensure");
    void (*release)(int) = (void (*)(int))dlsym(RTLD_DEFAULT, "PyGILState_Release");
    void *(*import)(const char *) = (void *(*)(const char *))dlsym(RTLD_DEFAULT, "PyImport_ImportModule");
    void (*decref)(void *) = (void (*)(void *))dlsym(RTLD_DEFAULT, "Py_DecRef");
    void (*clear)(void) = (void (*)(void))dlsym(RTLD_DEFAULT, "PyErr_Clear");
    if (!ensure || !release || !import || !decref || !clear) {
        snprintf(missing, missing_size, "the Python C API");
        return 1;
    }
    /* the packages, not their heavy subpackages: scipy.integrate (0.25 s) is imported only by the
       plant's adaptive integrator, when it runs, and comes with any scipy */
    static const char *const modules[] = {"numpy", "scipy"};
    int result = 2;
    int gil = ensure();
    for (size_t i = 0; i < sizeof modules / sizeof modules[0]; ++i) {
        void *module = import(modules[i]);
        if (module == NULL) {
            clear();
            snprintf(missing, missing_size, "%s", modules[i]);
            result = 1;
            break;
        }
        decref(module);
    }
    release(gil);
    return result;
}

static int load_inner(Instance *instance) {
    pthread_mutex_lock(&inner_lock);
    int ok = inner_handle != NULL;
    if (!ok) {
        const char *self = own_library_path();
        char path[PATH_MAX];
        if (self == NULL) {
            logf_(instance, fmi2Error, "cannot locate this FMU's binary (dladdr failed)");
        } else {
            snprintf(path, sizeof path, "%s", self);
            char *dot = strrchr(path, '.');
            if (dot != NULL && strcmp(dot, ".so") == 0) *dot = '\0';
            strncat(path, WRAPPER_SUFFIX, sizeof path - strlen(path) - 1);
            void *handle = dlopen(path, RTLD_NOW | RTLD_LOCAL);
            if (handle == NULL) {
                logf_(instance, fmi2Error, "cannot load pythonfmu's wrapper %s: %s", path, dlerror());
            } else {
                ok = 1;
#define LOOK_UP(ret, name, args)                                            \
    if ((inner.name = (ret(*) args)dlsym(handle, #name)) == NULL) {          \
        logf_(instance, fmi2Error, "%s lacks the function %s", path, #name); \
        ok = 0;                                                             \
    }
                FORWARDED(LOOK_UP)
#undef LOOK_UP
                inner.finalizePythonInterpreter = (void (*)(void))dlsym(handle, "finalizePythonInterpreter");
                if (ok) inner_handle = handle;
                /* else: keep it loaded anyway; unloading a half-used pythonfmu library is unsafe */
            }
        }
    }
    pthread_mutex_unlock(&inner_lock);
    return ok;
}

/*
 * pythonfmu 0.7.0's wrapper keeps a static shared_ptr<PyState> and clears it again from an ELF
 * destructor at exit, after the C++ static destructors destroyed it: a use-after-free that valgrind
 * shows every time and that glibc turned into "corrupted double-linked list" aborts, depending on
 * heap layout. This project's slaves call finalizePythonInterpreter from Python's atexit, before
 * those destructors (fmu_common/slave_core.py, _reset_wrapper_state); the launcher registers the
 * same call once per process for any slave it forwards to in process, this project's or not
 * (a second call does nothing). Through ctypes, as the slaves do: it releases the GIL for the call.
 */
static void reset_wrapper_at_python_exit(void) {
    static int registered = 0;
    const char *self = own_library_path();
    void *(*import_module)(const char *) = (void *(*)(const char *))dlsym(RTLD_DEFAULT, "PyImport_ImportModule");
    int (*gil_ensure)(void) = (int (*)(void))dlsym(RTLD_DEFAULT, "PyGILState_Ensure");
    void (*gil_release)(int) = (void (*)(int))dlsym(RTLD_DEFAULT, "PyGILState_Release");
    void *(*call_method)(void *, const char *, const char *, ...) =
        (void *(*)(void *, const char *, const char *, ...))dlsym(RTLD_DEFAULT, "PyObject_CallMethod");
    void *(*get_attr)(void *, const char *) = (void *(*)(void *, const char *))dlsym(RTLD_DEFAULT,
                                                                                   "PyObject_GetAttrString");
    void (*decref)(void *) = (void (*)(void *))dlsym(RTLD_DEFAULT, "Py_DecRef");
    void (*err_clear)(void) = (void (*)(void))dlsym(RTLD_DEFAULT, "PyErr_Clear");
    if (self == NULL || !import_module || !gil_ensure || !gil_release || !call_method || !get_attr || !decref ||
        !err_clear)
        return;
    pthread_mutex_lock(&inner_lock);
    int first = !registered;
    registered = 1;
    pthread_mutex_unlock(&inner_lock);
    if (!first) return;
    int gil = gil_ensure();
    void *ctypes = import_module("ctypes");
    void *atexit = import_module("atexit");
    void *library = ctypes != NULL ? call_method(ctypes, "CDLL", "si", self, RTLD_NOLOAD | RTLD_NOW) : NULL;
    void *reset = library != NULL ? get_attr(library, "finalizePythonInterpreter") : NULL;
    void *done = reset != NULL && atexit != NULL ? call_method(atexit, "register", "O", reset) : NULL;
    if (done == NULL) err_clear(); /* then the late destructor runs as in a plain pythonfmu FMU */
    void *held[] = {done, reset, library, atexit, ctypes};
    for (size_t i = 0; i < sizeof held / sizeof held[0]; ++i)
        if (held[i] != NULL) decref(held[i]);
    gil_release(gil);
}

/* pythonfmu's process-wide state reset (the adapters call it from Python's atexit) */
EXPORT void finalizePythonInterpreter(void) {
    pthread_mutex_lock(&inner_lock);
    void (*reset)(void) = inner_handle != NULL ? inner.finalizePythonInterpreter : NULL;
    pthread_mutex_unlock(&inner_lock);
    if (reset != NULL) reset();
}

/* ------------------------------------------------------------------ buffers and the socket */

static int reserve(Buffer *buffer, size_t extra) {
    if (buffer->length + extra <= buffer->capacity) return 1;
    if (extra > SIZE_MAX / 4 - buffer->length) return 0;
    size_t capacity = buffer->capacity ? buffer->capacity : 256;
    while (capacity < buffer->length + extra) capacity *= 2;
    unsigned char *data = realloc(buffer->data, capacity);
    if (data == NULL) return 0;
    buffer->data = data;
    buffer->capacity = capacity;
    return 1;
}

/* append; an append that does not fit marks the buffer failed, and transact sends nothing */
static void put(Buffer *buffer, const void *data, size_t length) {
    if (buffer->failed) return;
    if (!reserve(buffer, length)) {
        buffer->failed = 1;
        return;
    }
    if (length > 0) memcpy(buffer->data + buffer->length, data, length);
    buffer->length += length;
}

static void put_u32(Buffer *buffer, uint32_t value) { put(buffer, &value, 4); }
static void put_u8(Buffer *buffer, unsigned char value) { put(buffer, &value, 1); }
static void put_f64(Buffer *buffer, double value) { put(buffer, &value, 8); }
static void put_string(Buffer *buffer, const char *text) {
    uint32_t length = text != NULL ? (uint32_t)strlen(text) : 0;
    put_u32(buffer, length);
    put(buffer, text, length);
}

static double monotonic_seconds(void) {
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    return (double)now.tv_sec + 1e-9 * (double)now.tv_nsec;
}

/* waitpid(pid, status, 0), again when a signal interrupts it */
static pid_t reap(pid_t pid, int *status) {
    pid_t done;
    do done = waitpid(pid, status, 0);
    while (done < 0 && errno == EINTR);
    return done;
}

/* kill the worker and wait for it (SIGKILL ends even a stopped process) */
static void kill_worker(pid_t pid) {
    kill(pid, SIGKILL);
    reap(pid, NULL);
}

/* this process's end of the socket: shut down (for every copy a fork made), then closed */
static void close_socket(Instance *instance) {
    if (instance->socket < 0) return;
    /* a forked child freeing its copy of an instance must not cut its parent's connection */
    if (getpid() == instance->owner) shutdown(instance->socket, SHUT_RDWR);
    close(instance->socket);
    instance->socket = -1;
}

static const char *describe_exit(pid_t pid, char *text, size_t size) {
    int status;
    pid_t done = 0;
    /* the socket closed: the worker is exiting; give it a moment to become reapable */
    for (int i = 0; i < 200 && (done = waitpid(pid, &status, WNOHANG)) == 0; ++i) usleep(5000);
    if (done == 0) {
        kill(pid, SIGKILL);
        done = reap(pid, &status);
    }
    if (done != pid) snprintf(text, size, "its exit status is unknown");
    else if (WIFSIGNALED(status)) snprintf(text, size, "it was killed by signal %d (%s)", WTERMSIG(status),
                                           strsignal(WTERMSIG(status)));
    else snprintf(text, size, "it exited with status %d", WEXITSTATUS(status));
    return text;
}

/* the worker is gone or useless: make sure it ends, and fail every later call */
static fmi2Status worker_failed(Instance *instance, const char *function, const char *what, int hung) {
    char how[128] = "";
    if (instance->pid > 0) {
        if (hung) {
            kill_worker(instance->pid);
        } else {
            describe_exit(instance->pid, how, sizeof how);
        }
        logf_(instance, fmi2Error, "%s: the model's worker process (pid %d) %s%s%s; this instance cannot continue",
              function, (int)instance->pid, what, how[0] ? ": " : "", how);
    } else {
        logf_(instance, fmi2Error, "%s: %s", function, what);
    }
    instance->pid = -1;
    close_socket(instance);
    instance->broken = 1;
    return fmi2Error;
}

/* 1: sent; 0: the worker closed its end (or another error); -1: the deadline passed first (a worker
   that stops reading, e.g. SIGSTOPped, fills the socket's buffer, and a plain send would block) */
static int send_all(int fd, const unsigned char *data, size_t length, double deadline) {
    while (length > 0) {
        /* MSG_NOSIGNAL: a dead worker must not SIGPIPE the host */
        ssize_t sent = send(fd, data, length, MSG_NOSIGNAL | MSG_DONTWAIT);
        if (sent >= 0) {
            data += sent;
            length -= (size_t)sent;
            continue;
        }
        if (errno == EINTR) continue;
        if (errno != EAGAIN && errno != EWOULDBLOCK) return 0;
        double left = deadline - monotonic_seconds();
        if (left <= 0) return -1;
        struct pollfd poller = {fd, POLLOUT, 0};
        int ready = poll(&poller, 1, left > 2e6 ? 2000000000 : (int)(left * 1000.0) + 1);
        if (ready < 0 && errno != EINTR) return 0;
    }
    return 1;
}

/* 1: read; 0: end of file or error; -1: timed out. Reads ahead, so that a reply's header and
   payload usually take one poll and one recv together. */
static int receive_all(Instance *instance, unsigned char *data, size_t length, double deadline) {
    while (length > 0) {
        if (instance->ahead_start < instance->ahead_end) {
            size_t n = instance->ahead_end - instance->ahead_start;
            if (n > length) n = length;
            memcpy(data, instance->ahead + instance->ahead_start, n);
            instance->ahead_start += n;
            data += n;
            length -= n;
            continue;
        }
        double left = deadline - monotonic_seconds();
        if (left <= 0) return -1;
        struct pollfd poller = {instance->socket, POLLIN, 0};
        int ready = poll(&poller, 1, left > 2e6 ? 2000000000 : (int)(left * 1000.0) + 1);
        if (ready < 0 && errno == EINTR) continue;
        if (ready < 0) return 0;
        if (ready == 0) continue; /* the loop re-checks the deadline */
        int direct = length >= sizeof instance->ahead;
        ssize_t got = recv(instance->socket, direct ? data : instance->ahead, direct ? length : sizeof instance->ahead, 0);
        if (got < 0 && (errno == EINTR || errno == EAGAIN)) continue;
        if (got <= 0) return 0;
        if (direct) {
            data += got;
            length -= (size_t)got;
        } else {
            instance->ahead_start = 0;
            instance->ahead_end = (size_t)got;
        }
    }
    return 1;
}

/* --- the buffered Real inputs, in both paths: fmi2SetReal of inputs only is kept here until the next
   call (the worker path: the next request carries them; in process: doStep stores them in the slave
   first, inputs_to_slave, and any other call sets them through pythonfmu's fmi2SetReal first) */

static int inputs_only(const Instance *instance, const fmi2ValueReference vr[], size_t nvr) {
    for (size_t i = 0; i < nvr; ++i)
        if (vr[i] >= instance->vr_count || instance->vr_kind[vr[i]] != RNFC_VR_REAL_INPUT) return 0;
    return 1;
}

/* keep the values (a later set of the same input replaces the earlier one, in its place) */
static void buffer_inputs(Instance *instance, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    for (size_t i = 0; i < nvr; ++i) {
        fmi2ValueReference r = vr[i];
        instance->pending_value[r] = value[i];
        if (instance->pending_stamp[r] != instance->pending_epoch) {
            instance->pending_stamp[r] = instance->pending_epoch;
            instance->pending_list[instance->pending_count++] = r;
        }
    }
}

/* the buffered inputs have reached the model */
static void inputs_delivered(Instance *instance) {
    instance->pending_count = 0;
    if (++instance->pending_epoch == 0) {
        memset(instance->pending_stamp, 0, sizeof(uint32_t) * instance->vr_count);
        instance->pending_epoch = 1;
    }
}

/* start a request: header placeholder and the buffered inputs */
static void begin_request(Instance *instance, uint32_t op) {
    Buffer *out = &instance->out;
    out->length = 0;
    out->failed = 0;
    put_u32(out, op);
    put_u32(out, 0);
    put_u32(out, instance->pending_count);
    for (uint32_t i = 0; i < instance->pending_count; ++i) put_u32(out, instance->pending_list[i]);
    for (uint32_t i = 0; i < instance->pending_count; ++i)
        put_f64(out, instance->pending_value[instance->pending_list[i]]);
}

/*
 * Read one reply: forward its log frames to the host's logger, leave the result's data in
 * instance->in. Returns 1 (and the worker's status), 0 at end of file, -1 at the deadline,
 * -2 for a malformed reply, -3 for a frame that does not fit in memory.
 */
static int receive_reply(Instance *instance, double deadline, fmi2Status *status_out) {
    for (;;) {
        uint32_t header[2];
        int got = receive_all(instance, (unsigned char *)header, sizeof header, deadline);
        if (got == 1) {
            instance->in.length = 0;
            if (header[1] > (1u << 30)) return -2;
            if (!reserve(&instance->in, (size_t)header[1] + 1)) return -3;
            got = receive_all(instance, instance->in.data, header[1], deadline);
        }
        if (got != 1) return got;
        unsigned char *data = instance->in.data;
        uint32_t length = header[1];
        if (length < 4) return -2;
        int32_t status;
        memcpy(&status, data, 4);
        if (header[0] == RNFC_FRAME_LOG) {
            uint32_t category_length;
            if (length < 8) return -2;
            memcpy(&category_length, data + 4, 4);
            if (category_length > length - 8) return -2;
            /* the worker sends every message; log_message filters them as in process */
            char *category = strndup((char *)data + 8, category_length);
            data[length] = '\0'; /* reserve() left room */
            if (category != NULL)
                log_message(instance, (fmi2Status)status, category, (char *)data + 8 + category_length);
            free(category);
            continue;
        }
        if (header[0] != RNFC_FRAME_RESULT || status < fmi2OK || status > fmi2Pending) return -2;
        instance->in.length = length;
        *status_out = (fmi2Status)status;
        return 1;
    }
}

/*
 * Send the request in instance->out, forward the log frames of the reply, and leave the result's
 * data in instance->in (data, length). Returns the worker's status, or fmi2Error after a failure
 * of the worker itself.
 */
static fmi2Status transact(Instance *instance, const char *function) {
    if (instance->broken) {
        logf_(instance, fmi2Error, "%s: the model's worker process has failed before; this instance cannot continue",
              function);
        return fmi2Error;
    }
    Buffer *out = &instance->out;
    size_t pending_bytes = 12 + 12 * (size_t)instance->pending_count;
    if (out->failed || out->length < pending_bytes) {
        /* nothing was sent: the worker and the buffered inputs are as they were */
        logf_(instance, fmi2Error, "%s: out of memory (the request to the model's worker did not fit); "
              "nothing was sent", function);
        return fmi2Error;
    }
    uint32_t body = (uint32_t)(out->length - pending_bytes);
    memcpy(out->data + 4, &body, 4);
    /* one deadline for the whole call: sending the request and waiting for the reply */
    double deadline = monotonic_seconds() + instance->timeout;
    int sent = send_all(instance->socket, out->data, out->length, deadline);
    if (sent == 0) return worker_failed(instance, function, "closed its connection", 0);
    if (sent < 0) {
        char what[160];
        snprintf(what, sizeof what, "did not accept the request within %g s (RNFC_FMU_TIMEOUT) and was killed",
                 instance->timeout);
        return worker_failed(instance, function, what, 1);
    }
    inputs_delivered(instance); /* they are with the worker now */
    fmi2Status status;
    int got = receive_reply(instance, deadline, &status);
    if (got == 1) return status;
    if (got == 0) return worker_failed(instance, function, "ended unexpectedly", 0);
    if (got == -2) return worker_failed(instance, function, "sent a malformed reply", 1);
    if (got == -3) return worker_failed(instance, function, "sent a reply that does not fit in memory", 1);
    char what[160];
    snprintf(what, sizeof what, "did not answer within %g s (RNFC_FMU_TIMEOUT) and was killed", instance->timeout);
    return worker_failed(instance, function, what, 1);
}

/* the result's data after the status; NULL unless at least `length` bytes are there */
static const unsigned char *result_data(Instance *instance, size_t length) {
    return instance->in.length >= 4 + length ? instance->in.data + 4 : NULL;
}

/* ------------------------------------------------------------------ starting the worker */

/* the interpreter, by its absolute path: a relative one would be looked up from the host's current
   folder, whatever that is (execve takes a name without '/' relative to it too) */
static char *python_path(Instance *instance, const char *resources) {
    const char *override = getenv("RNFC_FMU_PYTHON");
    if (override != NULL && override[0] != '\0') {
        if (override[0] != '/') {
            logf_(instance, fmi2Error, "fmi2Instantiate: RNFC_FMU_PYTHON=%s is not an absolute path; name the "
                  "interpreter by its absolute path (e.g. the output of 'command -v python3')", override);
            return NULL;
        }
        return strdup(override);
    }
    char file[PATH_MAX];
    snprintf(file, sizeof file, "%s/%s", resources, PYTHON_FILE);
    FILE *stream = fopen(file, "r");
    if (stream == NULL) {
        logf_(instance, fmi2Error, "fmi2Instantiate: cannot read %s (%s), which names the Python interpreter that "
              "runs the model; set RNFC_FMU_PYTHON to one with numpy and scipy",
              file, strerror(errno));
        return NULL;
    }
    char line[PATH_MAX] = "";
    char *read = fgets(line, sizeof line, stream);
    fclose(stream);
    line[strcspn(line, "\r\n")] = '\0';
    if (read == NULL || line[0] == '\0') {
        logf_(instance, fmi2Error, "fmi2Instantiate: %s names no Python interpreter; set RNFC_FMU_PYTHON", file);
        return NULL;
    }
    if (line[0] != '/') {
        logf_(instance, fmi2Error, "fmi2Instantiate: %s names %s, which is not an absolute path; rebuild with "
              "'rnfc-cosim build --python PATH' or set RNFC_FMU_PYTHON to an absolute path", file, line);
        return NULL;
    }
    return strdup(line);
}

static double timeout_seconds(Instance *instance) {
    const char *text = getenv("RNFC_FMU_TIMEOUT");
    if (text == NULL || text[0] == '\0') return DEFAULT_TIMEOUT_S;
    char *end;
    double value = strtod(text, &end);
    if (*end != '\0' || !(value > 0) || value > 1e7) {
        logf_(instance, fmi2Warning, "RNFC_FMU_TIMEOUT=%s is not a positive number of seconds; using %g s", text,
              DEFAULT_TIMEOUT_S);
        return DEFAULT_TIMEOUT_S;
    }
    return value;
}

static void close_from(int first) {
#ifdef SYS_close_range
    if (syscall(SYS_close_range, (unsigned)first, ~0u, 0) == 0) return;
#endif
    long last = sysconf(_SC_OPEN_MAX);
    if (last < 0 || last > 65536) last = 65536;
    for (int fd = first; fd < last; ++fd) close(fd);
}

/* fork + exec the interpreter on the worker script: the worker's fd 3 is its end of the socket, fd 4
   the host's stderr; its stdout and stderr go to `startup_error` until it has started. -E: the
   interpreter ignores every PYTHON* variable of the host's (PYTHONHOME, PYTHONPATH, ...), which a
   tool with a Python of its own sets for that one; the script's folder is still first on sys.path. */
static pid_t spawn_worker(const char *python, const char *script, int socket_end, int startup_error) {
    char *const argv[] = {(char *)python, "-E", (char *)script, NULL};
    pid_t pid = fork();
    if (pid != 0) return pid;
    /* the child: only async-signal-safe calls until exec */
    int a = fcntl(socket_end, F_DUPFD, 10);
    int b = fcntl(2, F_DUPFD, 10);
    int e = fcntl(startup_error, F_DUPFD, 10);
    int null = open("/dev/null", O_RDWR);
    if (null >= 0 && null < 10) null = fcntl(null, F_DUPFD, 10); /* not onto 0-4 before the dup2s below */
    if (b < 0) b = null;
    dup2(null, 0);
    dup2(e, 1);
    dup2(e, 2);
    dup2(a, 3);
    dup2(b, 4);
    close_from(5);
    sigset_t none;
    sigemptyset(&none);
    sigprocmask(SIG_SETMASK, &none, NULL);
    signal(SIGPIPE, SIG_DFL);
    execve(python, argv, environ);
    const char *reason = strerror(errno);
    (void)!write(2, "cannot execute ", 15);
    (void)!write(2, python, strlen(python));
    (void)!write(2, ": ", 2);
    (void)!write(2, reason, strlen(reason));
    _exit(127);
}

/* read what the worker wrote to stderr while starting (the interpreter's own errors) */
static void drain_startup_error(int fd, char *kept, size_t *kept_length) {
    char chunk[1024];
    for (;;) {
        struct pollfd poller = {fd, POLLIN, 0};
        if (poll(&poller, 1, 0) <= 0) return;
        ssize_t got = read(fd, chunk, sizeof chunk);
        if (got <= 0) return;
        for (ssize_t i = 0; i < got; ++i) {
            if (*kept_length == STDERR_KEPT - 1) { /* keep the end: tracebacks end with the cause */
                memmove(kept, kept + STDERR_KEPT / 2, STDERR_KEPT / 2 - 1);
                *kept_length = STDERR_KEPT / 2 - 1;
            }
            kept[(*kept_length)++] = chunk[i];
        }
        kept[*kept_length] = '\0';
    }
}

static int allocate_tables(Instance *instance, uint32_t count) {
    instance->vr_count = count;
    size_t n = count ? count : 1;
    instance->vr_kind = calloc(n, 1);
    instance->pending_value = calloc(n, sizeof(double));
    instance->pending_stamp = calloc(n, sizeof(uint32_t));
    instance->pending_list = calloc(n, sizeof(uint32_t));
    instance->cached_value = calloc(n, sizeof(double));
    instance->cached_stamp = calloc(n, sizeof(uint32_t));
    instance->asked_stamp = calloc(n, sizeof(uint32_t));
    instance->asked_list = calloc(n, sizeof(uint32_t));
    instance->prefetch_list = calloc(n, sizeof(uint32_t));
    instance->pending_epoch = instance->cache_epoch = instance->asked_epoch = 1;
    return instance->vr_kind && instance->pending_value && instance->pending_stamp && instance->pending_list &&
           instance->cached_value && instance->cached_stamp && instance->asked_stamp && instance->asked_list &&
           instance->prefetch_list;
}

static void forget_categories(Instance *instance) {
    for (size_t i = 0; i < instance->category_count; ++i) free(instance->categories[i]);
    free(instance->categories);
    instance->categories = NULL;
    instance->category_count = 0;
}

static void free_instance_memory(Instance *instance) {
    forget_categories(instance);
    free(instance->states);
    free(instance->name);
    free(instance->vr_kind);
    free(instance->pending_value);
    free(instance->pending_stamp);
    free(instance->pending_list);
    free(instance->cached_value);
    free(instance->cached_stamp);
    free(instance->asked_stamp);
    free(instance->asked_list);
    free(instance->prefetch_list);
    free(instance->boundary);
    free(instance->output_slot);
    free(instance->input_attribute);
    free(instance->pending_ordered);
    free(instance->out.data);
    free(instance->in.data);
    instance->magic = 0;
    free(instance);
}

static void stop_worker(Instance *instance) {
    close_socket(instance); /* the worker reads end of file and exits */
    if (instance->pid > 0 && getpid() == instance->owner) {
        int done = 0;
        for (int i = 0; i < 400 && !done; ++i) { /* up to 2 s, then it is killed */
            pid_t result = waitpid(instance->pid, NULL, WNOHANG);
            if (result == instance->pid || (result < 0 && errno == ECHILD)) done = 1;
            else usleep(i < 20 ? 250 : 5000);
        }
        if (!done) kill_worker(instance->pid);
    }
    instance->pid = -1;
}

static int start_worker(Instance *instance, const char *guid, const char *uri, int visible, const char *reason) {
    char *resources = resources_path(uri);
    if (resources == NULL) {
        logf_(instance, fmi2Error, "fmi2Instantiate: fmuResourceLocation %s is not a local file URI",
              uri ? uri : "(null)");
        return 0;
    }
    char *python = python_path(instance, resources);
    if (python == NULL) {
        free(resources);
        return 0;
    }
    instance->timeout = timeout_seconds(instance);
    if (reason != NULL) logf_(instance, fmi2OK, "%s; the model runs in a worker process (%s)", reason, python);
    char script[PATH_MAX];
    snprintf(script, sizeof script, "%s/%s", resources, WORKER_SCRIPT);

    int pair[2] = {-1, -1}, error_pipe[2] = {-1, -1};
    int ok = 0;
    if (socketpair(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0, pair) != 0 || pipe2(error_pipe, O_CLOEXEC) != 0) {
        logf_(instance, fmi2Error, "fmi2Instantiate: cannot create the worker's pipes: %s", strerror(errno));
        goto done;
    }
    if (access(python, X_OK) != 0) {
        logf_(instance, fmi2Error, "fmi2Instantiate: the Python interpreter %s that runs this model %s (%s); "
              "rebuild with 'rnfc-cosim build --python PATH' or set RNFC_FMU_PYTHON",
              python, errno == ENOENT ? "does not exist" : "cannot be executed", strerror(errno));
        goto done;
    }
    instance->pid = spawn_worker(python, script, pair[1], error_pipe[1]);
    close(pair[1]);
    close(error_pipe[1]);
    pair[1] = error_pipe[1] = -1;
    if (instance->pid < 0) {
        logf_(instance, fmi2Error, "fmi2Instantiate: cannot start the worker process: %s", strerror(errno));
        goto done;
    }
    instance->socket = pair[0];
    pair[0] = -1;

    begin_request(instance, RNFC_OP_INSTANTIATE);
    put_u32(&instance->out, RNFC_PROTOCOL_VERSION);
    put_u8(&instance->out, (unsigned char)(visible != 0));
    put_u8(&instance->out, (unsigned char)(instance->logging_on != 0));
    put_string(&instance->out, instance->name);
    put_string(&instance->out, resources);
    put_string(&instance->out, guid);
    put_u8(&instance->out, (unsigned char)RNFC_FMI_VERSION); /* the worker runs the slave of this face */
    if (instance->out.failed) {
        logf_(instance, fmi2Error, "fmi2Instantiate: out of memory");
        goto done;
    }
    size_t body = instance->out.length - 12;
    memcpy(instance->out.data + 4, &(uint32_t){(uint32_t)body}, 4);
    double deadline = monotonic_seconds() + instance->timeout;
    if (send_all(instance->socket, instance->out.data, instance->out.length, deadline) != 1) {
        /* fall through: a worker that ended reports its stderr below, one that hangs times out */
    }

    /* wait for the reply while collecting the interpreter's stderr */
    char kept[STDERR_KEPT] = "";
    size_t kept_length = 0;
    int readable = 0;
    for (;;) {
        double left = deadline - monotonic_seconds();
        if (left <= 0) break;
        struct pollfd pollers[2] = {{instance->socket, POLLIN, 0}, {error_pipe[0], POLLIN, 0}};
        int ready = poll(pollers, 2, (int)(left * 1000.0) + 1);
        if (ready < 0 && errno != EINTR) break;
        if (ready > 0 && (pollers[1].revents & (POLLIN | POLLHUP))) {
            drain_startup_error(error_pipe[0], kept, &kept_length);
            if (pollers[1].revents & POLLHUP && !(pollers[1].revents & POLLIN)) {
                close(error_pipe[0]);
                error_pipe[0] = -1;
            }
        }
        if (ready > 0 && (pollers[0].revents & (POLLIN | POLLHUP | POLLERR))) {
            readable = 1;
            break;
        }
    }
    if (!readable) {
        char what[192];
        snprintf(what, sizeof what, "did not start within %g s (RNFC_FMU_TIMEOUT) and was killed", instance->timeout);
        worker_failed(instance, "fmi2Instantiate", what, 1);
        goto done;
    }
    fmi2Status status = fmi2Error;
    int got = receive_reply(instance, deadline, &status);
    if (got != 1) {
        if (error_pipe[0] >= 0) {
            usleep(20000);
            drain_startup_error(error_pipe[0], kept, &kept_length);
        }
        char how[128];
        describe_exit(instance->pid, how, sizeof how);
        logf_(instance, fmi2Error, "fmi2Instantiate: the model's worker %s %s failed to start (%s)%s%s",
              python, script, how, kept_length ? ": " : "", kept);
        instance->pid = -1; /* reaped by describe_exit; done: closes the socket */
        goto done;
    }
    if (status > fmi2Warning) {
        /* the worker logged why (interpreter version, missing numpy/scipy, the model's own error) */
        logf_(instance, fmi2Error, "fmi2Instantiate: the model's worker (%s) could not instantiate %s", python,
              instance->name);
        stop_worker(instance);
        goto done;
    }
    const unsigned char *data = result_data(instance, 4);
    uint32_t count = 0;
    if (data != NULL) memcpy(&count, data, 4);
    if (data == NULL || instance->in.length < 8 + (size_t)count || !allocate_tables(instance, count)) {
        worker_failed(instance, "fmi2Instantiate", "sent a malformed variable table", 1);
        goto done;
    }
    memcpy(instance->vr_kind, data + 4, count);
    ok = 1;
done:
    if (error_pipe[0] >= 0) close(error_pipe[0]);
    if (error_pipe[1] >= 0) close(error_pipe[1]);
    if (pair[0] >= 0) close(pair[0]);
    if (pair[1] >= 0) close(pair[1]);
    if (!ok) stop_worker(instance); /* closes the socket (every failure above), ends a worker still there */
    free(python);
    free(resources);
    return ok;
}

/* ------------------------------------------------------------------ the in-process boundary */

/*
 * FMI 2.0 build, MODE_FORWARD (protocol.h): the launcher keeps the Real inputs the host sets
 * (buffer_inputs, as the worker path does), serves fmi2GetReal of outputs from the slave's own
 * list of outputs, and takes the step itself, so a set/step/get loop costs one call into Python
 * per step, the slave's `_launcher_do_step`. All three are done in C, through the host's Python C
 * API, by the rules of the slave's own per-step paths (fmu_common/slave_core.py, `_get_reals` and
 * `_set_reals`; fmu_common/fmi_base.py, `do_step`):
 *
 * - fmi2GetReal of outputs only: `_outputs[slot]` of each, when `_outputs` is a list: what get_real
 *   returns then. Those that are None, computed when first read, are filled first by the slave's
 *   `_launcher_fill_outputs`, as get_real fills them. Otherwise (and when the fill fails) the call is
 *   forwarded.
 * - The buffered inputs, right before doStep: each stored as its attribute (a float), as set_real
 *   stores them, when all are finite and the slave holds no non-finite input (`_nonfinite_inputs`
 *   empty). Otherwise, and before every other forwarded call, they go through pythonfmu's
 *   fmi2SetReal, in the order the host first set them.
 * - fmi2DoStep (step_in_process): `_launcher_do_step(t, h)` runs `do_step`'s body; True is fmi2OK,
 *   False fmi2Discard (fmi2Terminated true from then on, the last successful time the step's start,
 *   as pythonfmu's wrapper answers and the worker path emulates), and the messages the step queued
 *   reach the host before the call returns, through pythonfmu's own delivery (a get of no
 *   variables, which ends, as each of its calls, by emptying the slave's log queue). None means
 *   the body raised: the slave keeps the exception, and pythonfmu's fmi2DoStep, called next, gets
 *   it from `do_step`, so a failure is reported by pythonfmu's own rules (fmi2Fatal, its message,
 *   its release of the slave's objects). This skips pythonfmu's per-step wrapper (the method looked
 *   up by a C string, the argument tuple, the empty log queue's polling): about 1 us per step.
 *
 * The GIL is taken for each of these (PyGILState_Ensure), so any thread may call.
 */

/* the host's Python C API (resolved once; python_host found Py_IsInitialized true) */
static struct {
    int (*is_initialized)(void);
    int (*gil_ensure)(void);
    void (*gil_release)(int);
    void *(*thread_dict)(void);                        /* PyThreadState_GetDict: borrowed */
    int (*dict_set)(void *, const char *, void *);
    void *(*dict_get)(void *, const char *);           /* borrowed */
    int (*dict_del)(void *, const char *);
    void *(*long_from_long)(long);
    long long (*long_as_long_long)(void *);
    void *(*call_method)(void *, const char *, const char *, ...);
    void *(*get_attr)(void *, void *);
    int (*set_attr)(void *, void *, void *);
    void *(*intern)(const char *);
    void *(*list_get_item)(void *, ssize_t);           /* borrowed */
    ssize_t (*object_size)(void *);
    void *(*float_from_double)(double);
    double (*float_as_double)(void *);
    ssize_t (*unicode_length)(void *);
    void (*incref)(void *);
    void (*decref)(void *);
    void (*err_clear)(void);
    void *(*err_occurred)(void);
    void *(*vectorcall_method)(void *, void *const *, size_t, void *); /* PyObject_VectorcallMethod (3.9+) */
    int (*is_true)(void *);
    void *none;                                                     /* Py_None */
    void *outputs_name, *nonfinite_name; /* interned "_outputs", "_nonfinite_inputs" */
    void *step_name, *log_queue_name;    /* interned "_launcher_do_step", "log_queue" */
    void *fill_name;                     /* interned "_launcher_fill_outputs" */
    int resolved; /* 1: all found; -1: some missing (the boundary is not used) */
} py;

/* with the GIL held (the names are interned then) */
static __attribute__((unused)) int python_api(void) {
    pthread_mutex_lock(&inner_lock);
    if (py.resolved == 0) {
#define RESOLVE(field, symbol) *(void **)&py.field = dlsym(RTLD_DEFAULT, symbol)
        RESOLVE(is_initialized, "Py_IsInitialized");
        RESOLVE(gil_ensure, "PyGILState_Ensure");
        RESOLVE(gil_release, "PyGILState_Release");
        RESOLVE(thread_dict, "PyThreadState_GetDict");
        RESOLVE(dict_set, "PyDict_SetItemString");
        RESOLVE(dict_get, "PyDict_GetItemString");
        RESOLVE(dict_del, "PyDict_DelItemString");
        RESOLVE(long_from_long, "PyLong_FromLong");
        RESOLVE(long_as_long_long, "PyLong_AsLongLong");
        RESOLVE(call_method, "PyObject_CallMethod");
        RESOLVE(get_attr, "PyObject_GetAttr");
        RESOLVE(set_attr, "PyObject_SetAttr");
        RESOLVE(intern, "PyUnicode_InternFromString");
        RESOLVE(list_get_item, "PyList_GetItem");
        RESOLVE(object_size, "PyObject_Size");
        RESOLVE(float_from_double, "PyFloat_FromDouble");
        RESOLVE(float_as_double, "PyFloat_AsDouble");
        RESOLVE(unicode_length, "PyUnicode_GetLength");
        RESOLVE(incref, "Py_IncRef");
        RESOLVE(decref, "Py_DecRef");
        RESOLVE(err_clear, "PyErr_Clear");
        RESOLVE(err_occurred, "PyErr_Occurred");
        RESOLVE(vectorcall_method, "PyObject_VectorcallMethod");
        RESOLVE(is_true, "PyObject_IsTrue");
        RESOLVE(none, "_Py_NoneStruct");
#undef RESOLVE
        int found = py.is_initialized && py.gil_ensure && py.gil_release && py.thread_dict && py.dict_set &&
                    py.dict_get && py.dict_del && py.long_from_long && py.long_as_long_long && py.call_method &&
                    py.get_attr && py.set_attr && py.intern && py.list_get_item && py.object_size &&
                    py.float_from_double && py.float_as_double && py.unicode_length && py.incref && py.decref &&
                    py.err_clear && py.err_occurred && py.vectorcall_method && py.is_true && py.none;
        if (found) {
            py.outputs_name = py.intern("_outputs");
            py.nonfinite_name = py.intern("_nonfinite_inputs");
            py.step_name = py.intern("_launcher_do_step");
            py.log_queue_name = py.intern("log_queue");
            py.fill_name = py.intern("_launcher_fill_outputs");
            if (py.outputs_name == NULL || py.nonfinite_name == NULL || py.step_name == NULL ||
                py.log_queue_name == NULL || py.fill_name == NULL) {
                py.err_clear();
                found = 0;
            }
        }
        py.resolved = found ? 1 : -1;
    }
    int ok = py.resolved == 1;
    pthread_mutex_unlock(&inner_lock);
    return ok;
}

/* with the GIL held: the slave's answer to a method call without arguments, as an integer (-1: none) */
static long long call_for_integer(void *slave, const char *method) {
    void *answer = py.call_method(slave, method, NULL);
    if (answer == NULL) {
        py.err_clear();
        return -1;
    }
    long long value = py.long_as_long_long(answer);
    py.decref(answer);
    if (value == -1 && py.err_occurred() != NULL) py.err_clear();
    return value;
}

/* with the GIL held: give `slave` (the object the offer reached) the boundary; a slave that cannot
   take it leaves the instance on the plain forwarded path */
static __attribute__((unused)) void attach_boundary(Instance *instance, void *slave) {
    long long count = call_for_integer(slave, "_launcher_vr_count");
    if (count < 0 || count > (1 << 24)) return;
    size_t n = count > 0 ? (size_t)count : 1;
    RnfcBoundary *boundary = calloc(1, sizeof *boundary);
    instance->output_slot = calloc(n, sizeof(uint32_t));
    instance->input_attribute = calloc(n, sizeof(void *));
    instance->pending_ordered = calloc(n, sizeof(double));
    if (boundary == NULL || !allocate_tables(instance, (uint32_t)count) || instance->output_slot == NULL ||
        instance->input_attribute == NULL || instance->pending_ordered == NULL) {
        free(boundary); /* the tables go with the instance */
        return;
    }
    boundary->magic = RNFC_BOUNDARY_MAGIC;
    boundary->version = RNFC_BOUNDARY_VERSION;
    boundary->vr_count = (uint32_t)count;
    boundary->kind = (uint64_t)(uintptr_t)instance->vr_kind;
    boundary->output_slot = (uint64_t)(uintptr_t)instance->output_slot;
    void *result = py.call_method(slave, "_attach_launcher_boundary", "K", (unsigned long long)(uintptr_t)boundary);
    if (result == NULL) py.err_clear();
    else py.decref(result);
    int ok = result != NULL && boundary->attached == 1;
    for (uint32_t r = 0; ok && r < (uint32_t)count; ++r) {
        if (instance->vr_kind[r] != RNFC_VR_REAL_INPUT) continue;
        void *name = py.call_method(slave, "_launcher_input_attribute", "I", (unsigned int)r);
        if (name == NULL || py.unicode_length(name) < 0) {
            py.err_clear();
            if (name != NULL) py.decref(name);
            ok = 0;
            break;
        }
        instance->input_attribute[r] = name;
    }
    if (!ok) {
        for (uint32_t r = 0; r < (uint32_t)count; ++r)
            if (instance->input_attribute[r] != NULL) py.decref(instance->input_attribute[r]);
        memset(instance->input_attribute, 0, n * sizeof(void *));
        free(boundary);
        return;
    }
    py.incref(slave);
    instance->slave = slave;
    instance->boundary = boundary;
}

/* the launcher's references into Python, before the instance is freed */
static void detach_boundary(Instance *instance) {
    if (instance->boundary == NULL) return;
    if (py.is_initialized()) { /* at the host's exit, after Python's: left to the process's end */
        int gil = py.gil_ensure();
        for (uint32_t r = 0; r < instance->vr_count; ++r)
            if (instance->input_attribute[r] != NULL) py.decref(instance->input_attribute[r]);
        py.decref(instance->slave);
        py.gil_release(gil);
    }
    instance->slave = NULL;
}

static fmi2Status deliver_inputs(Instance *instance);

/* with the GIL held: the offer put in the thread state's dict before pythonfmu constructs a slave
   (protocol.h); NULL when it cannot be made (the instance then stays on the forwarded path) */
static __attribute__((unused)) void *offer_boundary(void **dict) {
    *dict = py.thread_dict();
    void *offer = *dict != NULL ? py.long_from_long(RNFC_BOUNDARY_OFFER) : NULL;
    if (offer != NULL && py.dict_set(*dict, RNFC_BOUNDARY_KEY, offer) != 0) {
        py.err_clear();
        py.decref(offer);
        offer = NULL;
    }
    return offer;
}

/* with the GIL held: withdraw the offer, and attach the boundary to the slave that took it */
static __attribute__((unused)) void take_offer(Instance *instance, void *dict, void *offer, int constructed) {
    if (offer == NULL) return;
    void *slave = py.dict_get(dict, RNFC_BOUNDARY_KEY);
    if (slave != NULL) {
        py.incref(slave);
        if (py.dict_del(dict, RNFC_BOUNDARY_KEY) != 0) py.err_clear();
        if (slave != offer && constructed) attach_boundary(instance, slave);
        py.decref(slave);
    }
    py.decref(offer);
}

/* with the GIL held: drop the boundary, its tables and its references (the slave goes on without it) */
static __attribute__((unused)) void drop_boundary(Instance *instance) {
    if (instance->boundary == NULL) return;
    for (uint32_t r = 0; r < instance->vr_count; ++r)
        if (instance->input_attribute[r] != NULL) py.decref(instance->input_attribute[r]);
    py.decref(instance->slave);
    instance->slave = NULL;
    void **tables[] = {(void **)&instance->boundary, (void **)&instance->output_slot,
                       (void **)&instance->input_attribute, (void **)&instance->pending_ordered,
                       (void **)&instance->vr_kind, (void **)&instance->pending_value,
                       (void **)&instance->pending_stamp, (void **)&instance->pending_list,
                       (void **)&instance->cached_value, (void **)&instance->cached_stamp,
                       (void **)&instance->asked_stamp, (void **)&instance->asked_list,
                       (void **)&instance->prefetch_list};
    for (size_t i = 0; i < sizeof tables / sizeof tables[0]; ++i) {
        free(*tables[i]);
        *tables[i] = NULL;
    }
    instance->vr_count = 0;
    instance->pending_count = 0;
}

/* MODE_FORWARD with the boundary: pythonfmu 0.7.0's fmi2Reset constructs the slave class anew, so the
   boundary the old slave held is dropped and offered to the new one, as at instantiate (a boundary
   left on the old object would set the inputs of, and read the outputs of, a slave no longer stepped) */
static __attribute__((unused)) fmi2Status reset_in_process(Instance *instance) {
    fmi2Status delivered = deliver_inputs(instance);
    if (delivered > fmi2Warning) return delivered;
    int gil = py.gil_ensure();
    drop_boundary(instance);
    void *dict = NULL;
    void *offer = offer_boundary(&dict);
    fmi2Status status = inner.fmi2Reset(instance->inner);
    take_offer(instance, dict, offer, status <= fmi2Warning);
    py.gil_release(gil);
    return status;
}

/* pythonfmu's fmi2Instantiate, with the boundary offered to the slave it makes (protocol.h) */
static fmi2Component instantiate_in_process(Instance *instance, fmi2String instanceName, fmi2Type fmuType,
                                            fmi2String fmuGUID, fmi2String fmuResourceLocation, fmi2Boolean visible) {
#if RNFC_FMI_VERSION == 2
    if (python_api()) {
        /* the GIL is held from the offer to its withdrawal: a thread Python does not know keeps one
           thread state (and its dict) throughout, where pythonfmu's own Ensure/Release pair would
           make and drop one */
        int gil = py.gil_ensure();
        void *dict = NULL;
        void *offer = offer_boundary(&dict);
        fmi2Component made = inner.fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation,
                                                   &instance->forward_callbacks, visible, fmi2True);
        take_offer(instance, dict, offer, made != NULL);
        py.gil_release(gil);
        return made;
    }
#endif
    return inner.fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, &instance->forward_callbacks,
                                 visible, fmi2True);
}

/* MODE_FORWARD: set the buffered inputs through pythonfmu (the general path) */
static fmi2Status deliver_inputs(Instance *instance) {
    uint32_t n = instance->pending_count;
    if (n == 0) return fmi2OK;
    for (uint32_t i = 0; i < n; ++i) instance->pending_ordered[i] = instance->pending_value[instance->pending_list[i]];
    fmi2Status status = inner.fmi2SetReal(instance->inner, instance->pending_list, n, instance->pending_ordered);
    inputs_delivered(instance); /* as in the worker path: sent once, whatever the answer */
    return status;
}

/* MODE_FORWARD, before doStep, with the GIL held: the buffered inputs as set_real's per-step path
   stores them; 0 where that path does not apply (a non-finite value, one held already, a failure):
   deliver_inputs then */
static int inputs_to_slave(Instance *instance) {
    uint32_t n = instance->pending_count;
    if (n == 0) return 1;
    for (uint32_t i = 0; i < n; ++i) {
        double v = instance->pending_value[instance->pending_list[i]];
        if (!isfinite(v)) return 0; /* set_real's tracking of non-finite inputs applies */
    }
    int ok = 0;
    void *held = py.get_attr(instance->slave, py.nonfinite_name);
    if (held != NULL) {
        ok = py.object_size(held) == 0;
        py.decref(held);
    }
    for (uint32_t i = 0; ok && i < n; ++i) {
        uint32_t r = instance->pending_list[i];
        void *value = py.float_from_double(instance->pending_value[r]);
        ok = value != NULL && py.set_attr(instance->slave, instance->input_attribute[r], value) == 0;
        if (value != NULL) py.decref(value);
    }
    if (py.err_occurred() != NULL) py.err_clear();
    if (ok) inputs_delivered(instance);
    return ok; /* after a partial failure deliver_inputs sets them all again, in order */
}

/* What a step leaves for fmi2GetBooleanStatus(fmi2Terminated) and fmi2GetRealStatus(fmi2LastSuccessfulTime),
   in both paths, as pythonfmu's wrapper answers: a discard terminates from then on, at the step's start */
static void note_step(Instance *instance, fmi2Status status, fmi2Real t, fmi2Real h) {
    if (status == fmi2Discard) {
        instance->terminated = 1;
        instance->last_successful_time = t;
    } else if (status <= fmi2Warning) {
        instance->last_successful_time = t + h;
    }
}

/* MODE_FORWARD with the boundary: fmi2DoStep (see "the in-process boundary" above) */
static __attribute__((unused)) fmi2Status step_in_process(Instance *instance, fmi2Real t, fmi2Real h,
                                                          fmi2Boolean no_set_prior) {
    int gil = py.gil_ensure();
    if (!inputs_to_slave(instance)) {
        fmi2Status delivered = deliver_inputs(instance); /* pythonfmu's fmi2SetReal takes the GIL again */
        if (delivered > fmi2Warning) {
            py.gil_release(gil);
            return delivered;
        }
    }
    /* 1: stepped; 0: refused (a discard); -1: the step failed (the slave keeps why); -2: no call was
       made (no memory for two floats); -3: the call failed outside the step's own handling */
    int outcome = -2, queued = 0;
    void *time = py.float_from_double(t);
    void *size = time != NULL ? py.float_from_double(h) : NULL;
    if (size != NULL) {
        void *arguments[3] = {instance->slave, time, size};
        void *result = py.vectorcall_method(py.step_name, arguments, 3, NULL);
        if (result != NULL) {
            outcome = result == py.none ? -1 : py.is_true(result) != 0; /* as pythonfmu: an error is true */
            py.decref(result);
        } else {
            outcome = -3;
        }
    }
    if (time != NULL) py.decref(time);
    if (size != NULL) py.decref(size);
    if (outcome >= 0) {
        void *queue = py.get_attr(instance->slave, py.log_queue_name);
        if (queue != NULL) {
            queued = py.object_size(queue) > 0;
            py.decref(queue);
        }
    }
    if (py.err_occurred() != NULL) py.err_clear();
    py.gil_release(gil);
    if (outcome == -1 || outcome == -2) /* pythonfmu reports the failure, or takes the step itself */
        return inner.fmi2DoStep(instance->inner, t, h, no_set_prior);
    if (outcome == -3) { /* not handed on: the step may have run */
        logf_(instance, fmi2Fatal, "fmi2DoStep: the slave's _launcher_do_step raised (the step's own failures "
                                   "are caught inside it): the instance cannot go on");
        return fmi2Fatal;
    }
    if (queued) {
        fmi2ValueReference no_reference[1] = {0};
        fmi2Real no_value[1] = {0.0};
        (void)inner.fmi2GetReal(instance->inner, no_reference, 0, no_value);
    }
    fmi2Status status = outcome == 0 ? fmi2Discard : fmi2OK;
    instance->stepped_here = 1;
    note_step(instance, status, t, h);
    return status;
}

/* MODE_FORWARD: before a call forwarded to pythonfmu */
static fmi2Status before_forward(Instance *instance) {
    return instance->boundary != NULL ? deliver_inputs(instance) : fmi2OK;
}

/* with the GIL held: `_outputs[slot]` of each of `vr` into `value`; 1 when all are floats, 0 when one is
   None (computed when first read), -1 otherwise (`_outputs` is no list: none computed yet) */
static int read_outputs(const Instance *instance, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    void *outputs = py.get_attr(instance->slave, py.outputs_name);
    if (outputs == NULL) return -1;
    int read = 1;
    for (size_t i = 0; read == 1 && i < nvr; ++i) {
        void *item = py.list_get_item(outputs, (ssize_t)instance->output_slot[vr[i]]); /* not a list: NULL */
        if (item == py.none) read = 0;
        else if (item == NULL) read = -1;
        else {
            double v = py.float_as_double(item);
            if (v == -1.0 && py.err_occurred() != NULL) read = -1;
            else value[i] = v;
        }
    }
    py.decref(outputs);
    return read;
}

/* MODE_FORWARD: get_real's per-step path: 1 when all of `vr` are outputs the slave has computed, or
   computes when first read (`_launcher_fill_outputs`, as get_real fills them) */
static int outputs_from_slave(const Instance *instance, const fmi2ValueReference vr[], size_t nvr,
                              fmi2Real value[]) {
    if (nvr > 0 && (vr == NULL || value == NULL)) return 0;
    for (size_t i = 0; i < nvr; ++i)
        if (vr[i] >= instance->vr_count || instance->vr_kind[vr[i]] != RNFC_VR_REAL_OUTPUT) return 0;
    int gil = py.gil_ensure();
    int read = read_outputs(instance, vr, nvr, value);
    if (read == 0) {
        void *arguments[1] = {instance->slave};
        void *filled = py.vectorcall_method(py.fill_name, arguments, 1, NULL);
        if (filled != NULL) {
            if (py.is_true(filled) == 1) read = read_outputs(instance, vr, nvr, value);
            py.decref(filled);
        }
    }
    if (read != 1) py.err_clear();
    py.gil_release(gil);
    return read == 1;
}

/* ------------------------------------------------------------------ instance plumbing */

static Instance *as_instance(fmi2Component c) {
    Instance *instance = (Instance *)c;
    return instance != NULL && instance->magic == INSTANCE_MAGIC ? instance : NULL;
}

/*
 * The first statement of every fmi2 function that takes an instance: declares `instance` (and
 * returns fmi2Error when `c` is none of this library's); in process, returns what pythonfmu's
 * function returns for the arguments that follow the macro. Otherwise the code after it runs the
 * call in the worker.
 */
#define FORWARD_IF_IN_PROCESS(function)                                                             \
    Instance *instance = as_instance(c);                                                           \
    if (instance == NULL) return fmi2Error;                                                        \
    fmi2Status delivered_ = instance->mode == MODE_FORWARD ? before_forward(instance) : fmi2OK;    \
    if (delivered_ > fmi2Warning) return delivered_;                                               \
    if (instance->mode == MODE_FORWARD) return inner.function

/* --- the FMU states the host holds, in either path: fmi2FreeInstance frees what is left */

/* room for one more state, asked before a state is made (so that it can always be kept) */
static int reserve_state_slot(Instance *instance) {
    if (instance->state_count < instance->state_capacity) return 1;
    size_t capacity = instance->state_capacity ? 2 * instance->state_capacity : 8;
    void **states = realloc(instance->states, capacity * sizeof *states);
    if (states == NULL) return 0;
    instance->states = states;
    instance->state_capacity = capacity;
    return 1;
}

static void keep_state(Instance *instance, void *state) { instance->states[instance->state_count++] = state; }

static int is_kept_state(const Instance *instance, const void *state) {
    for (size_t i = 0; i < instance->state_count; ++i)
        if (instance->states[i] == state) return 1;
    return 0;
}

static void drop_state(Instance *instance, const void *state) {
    for (size_t i = 0; i < instance->state_count; ++i) {
        if (instance->states[i] == state) {
            instance->states[i] = instance->states[--instance->state_count];
            return;
        }
    }
}

/* a call that may change outputs: what doStep returned is no longer current */
static void forget_outputs(Instance *instance) {
    if (++instance->cache_epoch == 0) {
        memset(instance->cached_stamp, 0, sizeof(uint32_t) * instance->vr_count);
        instance->cache_epoch = 1;
    }
}

static fmi2Status simple_call(Instance *instance, uint32_t op, const char *function) {
    forget_outputs(instance);
    begin_request(instance, op);
    return transact(instance, function);
}

static int check_vrs(Instance *instance, const fmi2ValueReference vr[], size_t nvr, const char *function) {
    if (nvr > 0 && vr == NULL) {
        logf_(instance, fmi2Error, "%s: %zu value references, but the array is NULL", function, nvr);
        return 0;
    }
    if (nvr > (1u << 24)) {
        logf_(instance, fmi2Error, "%s: %zu value references is more than this FMU has", function, nvr);
        return 0;
    }
    return 1;
}

/* ------------------------------------------------------------------ the FMI 2.0 API */

API2 const char *fmi2GetTypesPlatform(void) { return "default"; }
API2 const char *fmi2GetVersion(void) { return "2.0"; }

API2 fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                     fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                                     fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance *instance = calloc(1, sizeof *instance);
    if (instance == NULL) return NULL;
    instance->magic = INSTANCE_MAGIC;
    instance->name = strdup(instanceName != NULL ? instanceName : "");
    if (functions != NULL) instance->callbacks = *functions;
    instance->logging_on = loggingOn != 0;
    instance->socket = -1;
    instance->pid = -1;
    instance->owner = getpid();
    if (fmuType != fmi2CoSimulation) {
        logf_(instance, fmi2Error, "fmi2Instantiate: this FMU supports co-simulation only");
        free_instance_memory(instance);
        return NULL;
    }
    char problem[160];
    if (fmuResourceLocation != NULL && strncmp(fmuResourceLocation, "file:", 5) == 0 &&
        bad_escape(fmuResourceLocation, problem, sizeof problem) != NULL) {
        logf_(instance, fmi2Error, "fmi2Instantiate: fmuResourceLocation %s %s", fmuResourceLocation, problem);
        free_instance_memory(instance);
        return NULL;
    }

    char missing[64] = "";
    const char *forced = getenv("RNFC_FMU_OUT_OF_PROCESS");
    int python = forced != NULL && strcmp(forced, "1") == 0 ? 0 : python_host(missing, sizeof missing);
    const char *reason = NULL;
    char because[160];
    if (python == 2) {
        if (load_inner(instance)) {
            reset_wrapper_at_python_exit();
            /* pythonfmu logs through forward_logger (it keeps the pointer: the struct lives in the
               instance), always with logging on: message_passes filters, as for the worker */
            instance->forward_callbacks = instance->callbacks;
            instance->forward_callbacks.logger = forward_logger;
            instance->forward_callbacks.componentEnvironment = instance;
            instance->inner = instantiate_in_process(instance, instanceName, fmuType, fmuGUID, fmuResourceLocation,
                                                     visible);
            if (instance->inner == NULL) {
                free_instance_memory(instance);
                return NULL;
            }
            instance->mode = MODE_FORWARD;
            return instance;
        }
        reason = "pythonfmu's wrapper could not be loaded";
    } else if (python == 1) {
        snprintf(because, sizeof because, "this Python process cannot import %s", missing);
        reason = because;
    } else if (forced != NULL && strcmp(forced, "1") == 0) {
        reason = "RNFC_FMU_OUT_OF_PROCESS=1";
    }
    instance->mode = MODE_WORKER;
    if (!start_worker(instance, fmuGUID, fmuResourceLocation, visible, reason)) {
        free_instance_memory(instance);
        return NULL;
    }
    return instance;
}

/* FMI 2.0: fmi2FreeInstance frees all memory of the instance, the FMU states not freed included */
API2 void fmi2FreeInstance(fmi2Component c) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return;
    if (instance->mode == MODE_FORWARD) {
        for (size_t i = 0; i < instance->state_count; ++i) {
            fmi2FMUstate state = instance->states[i];
            inner.fmi2FreeFMUstate(instance->inner, &state);
        }
        inner.fmi2FreeInstance(instance->inner);
        detach_boundary(instance);
    } else {
        stop_worker(instance); /* the worker's copies end with it */
        for (size_t i = 0; i < instance->state_count; ++i) {
            WorkerState *state = instance->states[i];
            free(state->serialized);
            state->magic = 0;
            free(state);
        }
    }
    instance->state_count = 0;
    free_instance_memory(instance);
}

/* both paths: kept here, applied by message_passes (pythonfmu itself always logs everything) */
API2 fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                                      const fmi2String categories[]) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return fmi2Error;
    if (nCategories > 0 && categories == NULL) {
        logf_(instance, fmi2Error, "fmi2SetDebugLogging: %zu categories, but the array is NULL", nCategories);
        return fmi2Error;
    }
    char **copies = nCategories > 0 ? calloc(nCategories, sizeof *copies) : NULL;
    if (nCategories > 0 && copies == NULL) {
        logf_(instance, fmi2Error, "fmi2SetDebugLogging: out of memory");
        return fmi2Error;
    }
    for (size_t i = 0; i < nCategories; ++i) {
        copies[i] = strdup(categories[i] != NULL ? categories[i] : "");
        if (copies[i] == NULL) {
            for (size_t j = 0; j < i; ++j) free(copies[j]);
            free(copies);
            logf_(instance, fmi2Error, "fmi2SetDebugLogging: out of memory");
            return fmi2Error;
        }
    }
    forget_categories(instance);
    instance->categories = copies;
    instance->category_count = nCategories;
    instance->logging_on = loggingOn != 0;
    return fmi2OK;
}

API2 fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                                      fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    FORWARD_IF_IN_PROCESS(fmi2SetupExperiment)(instance->inner, toleranceDefined, tolerance, startTime,
                                               stopTimeDefined, stopTime);
    forget_outputs(instance);
    begin_request(instance, RNFC_OP_SETUP_EXPERIMENT);
    put_u8(&instance->out, (unsigned char)(toleranceDefined != 0));
    put_f64(&instance->out, tolerance);
    put_f64(&instance->out, startTime);
    put_u8(&instance->out, (unsigned char)(stopTimeDefined != 0));
    put_f64(&instance->out, stopTime);
    instance->last_successful_time = startTime;
    return transact(instance, "fmi2SetupExperiment");
}

API2 fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    FORWARD_IF_IN_PROCESS(fmi2EnterInitializationMode)(instance->inner);
    return simple_call(instance, RNFC_OP_ENTER_INIT, "fmi2EnterInitializationMode");
}

API2 fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    FORWARD_IF_IN_PROCESS(fmi2ExitInitializationMode)(instance->inner);
    return simple_call(instance, RNFC_OP_EXIT_INIT, "fmi2ExitInitializationMode");
}

API2 fmi2Status fmi2Terminate(fmi2Component c) {
    FORWARD_IF_IN_PROCESS(fmi2Terminate)(instance->inner);
    return simple_call(instance, RNFC_OP_TERMINATE, "fmi2Terminate");
}

API2 fmi2Status fmi2Reset(fmi2Component c) {
    Instance *reset = as_instance(c);
    if (reset != NULL && reset->mode == MODE_FORWARD && reset->boundary != NULL) return reset_in_process(reset);
    FORWARD_IF_IN_PROCESS(fmi2Reset)(instance->inner);
    return simple_call(instance, RNFC_OP_RESET, "fmi2Reset");
}

API2 fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return fmi2Error;
    if (instance->mode == MODE_FORWARD) {
        if (instance->boundary != NULL) {
            if (outputs_from_slave(instance, vr, nvr, value)) return fmi2OK;
            fmi2Status delivered = deliver_inputs(instance);
            if (delivered > fmi2Warning) return delivered;
        }
        return inner.fmi2GetReal(instance->inner, vr, nvr, value);
    }
    if (!check_vrs(instance, vr, nvr, "fmi2GetReal")) return fmi2Error;
    int all_cached = !instance->broken;
    for (size_t i = 0; i < nvr; ++i) {
        fmi2ValueReference r = vr[i];
        if (r >= instance->vr_count || instance->vr_kind[r] != RNFC_VR_REAL_OUTPUT) {
            all_cached = 0;
            continue;
        }
        if (instance->asked_stamp[r] != instance->asked_epoch) { /* doStep will bring it next time */
            instance->asked_stamp[r] = instance->asked_epoch;
            instance->asked_list[instance->asked_count++] = r;
        }
        if (instance->cached_stamp[r] == instance->cache_epoch) value[i] = instance->cached_value[r];
        else all_cached = 0;
    }
    if (all_cached) return fmi2OK;
    begin_request(instance, RNFC_OP_GET_REAL);
    put_u32(&instance->out, (uint32_t)nvr);
    put(&instance->out, vr, 4 * nvr);
    fmi2Status status = transact(instance, "fmi2GetReal");
    const unsigned char *data = result_data(instance, 8 * nvr);
    if (status <= fmi2Warning && data != NULL) memcpy(value, data, 8 * nvr);
    else if (status <= fmi2Warning) return worker_failed(instance, "fmi2GetReal", "sent a short reply", 1);
    return status;
}

API2 fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return fmi2Error;
    if (instance->mode == MODE_FORWARD) {
        if (instance->boundary != NULL && (nvr == 0 || vr != NULL) && value != NULL && inputs_only(instance, vr, nvr)) {
            buffer_inputs(instance, vr, nvr, value); /* set right before the next call */
            return fmi2OK;
        }
        fmi2Status delivered = before_forward(instance);
        if (delivered > fmi2Warning) return delivered;
        return inner.fmi2SetReal(instance->inner, vr, nvr, value);
    }
    if (!check_vrs(instance, vr, nvr, "fmi2SetReal")) return fmi2Error;
    if (inputs_only(instance, vr, nvr) && !instance->broken) {
        buffer_inputs(instance, vr, nvr, value); /* they travel with the next request (normally the doStep) */
        return fmi2OK;
    }
    forget_outputs(instance);
    begin_request(instance, RNFC_OP_SET_REAL);
    put_u32(&instance->out, (uint32_t)nvr);
    put(&instance->out, vr, 4 * nvr);
    put(&instance->out, value, 8 * nvr);
    return transact(instance, "fmi2SetReal");
}

static fmi2Status get_ints(Instance *instance, uint32_t op, const char *function, const fmi2ValueReference vr[],
                           size_t nvr, int value[]) {
    if (!check_vrs(instance, vr, nvr, function)) return fmi2Error;
    begin_request(instance, op);
    put_u32(&instance->out, (uint32_t)nvr);
    put(&instance->out, vr, 4 * nvr);
    fmi2Status status = transact(instance, function);
    const unsigned char *data = result_data(instance, 4 * nvr);
    if (status <= fmi2Warning && data != NULL) memcpy(value, data, 4 * nvr);
    else if (status <= fmi2Warning) return worker_failed(instance, function, "sent a short reply", 1);
    return status;
}

static fmi2Status set_ints(Instance *instance, uint32_t op, const char *function, const fmi2ValueReference vr[],
                           size_t nvr, const int value[]) {
    if (!check_vrs(instance, vr, nvr, function)) return fmi2Error;
    forget_outputs(instance);
    begin_request(instance, op);
    put_u32(&instance->out, (uint32_t)nvr);
    put(&instance->out, vr, 4 * nvr);
    put(&instance->out, value, 4 * nvr);
    return transact(instance, function);
}

API2 fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    FORWARD_IF_IN_PROCESS(fmi2GetInteger)(instance->inner, vr, nvr, value);
    return get_ints(instance, RNFC_OP_GET_INTEGER, "fmi2GetInteger", vr, nvr, value);
}

API2 fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    FORWARD_IF_IN_PROCESS(fmi2GetBoolean)(instance->inner, vr, nvr, value);
    return get_ints(instance, RNFC_OP_GET_BOOLEAN, "fmi2GetBoolean", vr, nvr, value);
}

API2 fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                 const fmi2Integer value[]) {
    FORWARD_IF_IN_PROCESS(fmi2SetInteger)(instance->inner, vr, nvr, value);
    return set_ints(instance, RNFC_OP_SET_INTEGER, "fmi2SetInteger", vr, nvr, value);
}

API2 fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                 const fmi2Boolean value[]) {
    FORWARD_IF_IN_PROCESS(fmi2SetBoolean)(instance->inner, vr, nvr, value);
    return set_ints(instance, RNFC_OP_SET_BOOLEAN, "fmi2SetBoolean", vr, nvr, value);
}

/* strings returned by fmi2GetString stay valid until the next call on the instance (FMI 2.0, 2.1.7) */
API2 fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    FORWARD_IF_IN_PROCESS(fmi2GetString)(instance->inner, vr, nvr, value);
    if (!check_vrs(instance, vr, nvr, "fmi2GetString")) return fmi2Error;
    begin_request(instance, RNFC_OP_GET_STRING);
    put_u32(&instance->out, (uint32_t)nvr);
    put(&instance->out, vr, 4 * nvr);
    fmi2Status status = transact(instance, "fmi2GetString");
    if (status > fmi2Warning) return status;
    /* rewrite the reply in place to NUL-terminated strings: (u32 len, bytes) -> bytes '\0' */
    unsigned char *data = instance->in.data + 4, *end = instance->in.data + instance->in.length;
    for (size_t i = 0; i < nvr; ++i) {
        uint32_t length;
        if (end - data < 4) return worker_failed(instance, "fmi2GetString", "sent a short reply", 1);
        memcpy(&length, data, 4);
        if ((size_t)(end - data - 4) < length) return worker_failed(instance, "fmi2GetString", "sent a short reply", 1);
        memmove(data, data + 4, length);
        data[length] = '\0';
        value[i] = (fmi2String)data;
        data += length + 4;
    }
    return status;
}

API2 fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    FORWARD_IF_IN_PROCESS(fmi2SetString)(instance->inner, vr, nvr, value);
    if (!check_vrs(instance, vr, nvr, "fmi2SetString")) return fmi2Error;
    forget_outputs(instance);
    begin_request(instance, RNFC_OP_SET_STRING);
    put_u32(&instance->out, (uint32_t)nvr);
    put(&instance->out, vr, 4 * nvr);
    for (size_t i = 0; i < nvr; ++i) put_string(&instance->out, value[i]);
    return transact(instance, "fmi2SetString");
}

API2 fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                             fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return fmi2Error;
    if (instance->mode == MODE_FORWARD) {
        RnfcBoundary *boundary = instance->boundary;
        if (boundary == NULL)
            return inner.fmi2DoStep(instance->inner, currentCommunicationPoint, communicationStepSize,
                                    noSetFMUStatePriorToCurrentPoint);
        return step_in_process(instance, currentCommunicationPoint, communicationStepSize,
                               noSetFMUStatePriorToCurrentPoint);
    }
    /* ask for the outputs the host read since the previous step (or before it, if it read none) */
    if (instance->asked_count > 0) {
        memcpy(instance->prefetch_list, instance->asked_list, sizeof(uint32_t) * instance->asked_count);
        instance->prefetch_count = instance->asked_count;
        instance->asked_count = 0;
        if (++instance->asked_epoch == 0) {
            memset(instance->asked_stamp, 0, sizeof(uint32_t) * instance->vr_count);
            instance->asked_epoch = 1;
        }
    }
    forget_outputs(instance);
    begin_request(instance, RNFC_OP_DO_STEP);
    put_f64(&instance->out, currentCommunicationPoint);
    put_f64(&instance->out, communicationStepSize);
    put_u8(&instance->out, (unsigned char)(noSetFMUStatePriorToCurrentPoint != 0));
    put_u32(&instance->out, instance->prefetch_count);
    put(&instance->out, instance->prefetch_list, 4 * (size_t)instance->prefetch_count);
    fmi2Status status = transact(instance, "fmi2DoStep");
    if (status <= fmi2Warning || (status == fmi2Discard && !instance->broken))
        note_step(instance, status, currentCommunicationPoint, communicationStepSize);
    if (status <= fmi2Warning) {
        const unsigned char *data = result_data(instance, 4);
        uint32_t count = 0;
        if (data != NULL) memcpy(&count, data, 4);
        if (count == instance->prefetch_count && result_data(instance, 4 + 8 * (size_t)count) != NULL) {
            for (uint32_t i = 0; i < count; ++i) {
                uint32_t r = instance->prefetch_list[i];
                memcpy(&instance->cached_value[r], data + 4 + 8 * (size_t)i, 8);
                instance->cached_stamp[r] = instance->cache_epoch;
            }
        }
    }
    return status;
}

API2 fmi2Status fmi2CancelStep(fmi2Component c) {
    FORWARD_IF_IN_PROCESS(fmi2CancelStep)(instance->inner);
    logf_(instance, fmi2Error, "fmi2CancelStep: doStep never returns fmi2Pending here, so there is nothing to cancel");
    return fmi2Error;
}

/* --- FMU state: the state lives in the worker; the host holds a handle */

/* MODE_FORWARD: pythonfmu makes a new state object even for a state given to update (and loses the
   old one), so the old one, if it is one of this instance's, is freed here; every state made is kept */
static fmi2Status forwarded_new_state(Instance *instance, fmi2FMUstate before, fmi2Status status,
                                      fmi2FMUstate *FMUstate) {
    if (status > fmi2Warning || *FMUstate == NULL || *FMUstate == before) return status;
    if (before != NULL && is_kept_state(instance, before)) {
        drop_state(instance, before);
        inner.fmi2FreeFMUstate(instance->inner, &before);
    }
    keep_state(instance, *FMUstate); /* room was reserved before the call */
    return status;
}

API2 fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *instance = as_instance(c);
    if (instance == NULL || FMUstate == NULL) return fmi2Error;
    if (!reserve_state_slot(instance)) {
        logf_(instance, fmi2Error, "fmi2GetFMUstate: out of memory");
        return fmi2Error;
    }
    if (instance->mode == MODE_FORWARD) {
        fmi2Status delivered = before_forward(instance); /* the state holds the inputs set */
        if (delivered > fmi2Warning) return delivered;
        fmi2FMUstate before = *FMUstate;
        return forwarded_new_state(instance, before, inner.fmi2GetFMUstate(instance->inner, FMUstate), FMUstate);
    }
    WorkerState *state = (WorkerState *)*FMUstate;
    if (state != NULL && (state->magic != STATE_MAGIC || state->owner != instance)) {
        logf_(instance, fmi2Error, "fmi2GetFMUstate: the state given is not one of this instance's");
        return fmi2Error;
    }
    begin_request(instance, RNFC_OP_GET_STATE);
    put_u32(&instance->out, state != NULL ? state->id : 0);
    fmi2Status status = transact(instance, "fmi2GetFMUstate");
    const unsigned char *data = result_data(instance, 4);
    if (status > fmi2Warning) return status;
    if (data == NULL) return worker_failed(instance, "fmi2GetFMUstate", "sent a short reply", 1);
    if (state == NULL) {
        state = calloc(1, sizeof *state);
        if (state == NULL) {
            logf_(instance, fmi2Error, "fmi2GetFMUstate: out of memory");
            return fmi2Error;
        }
        state->magic = STATE_MAGIC;
        state->owner = instance;
        keep_state(instance, state);
    }
    memcpy(&state->id, data, 4);
    free(state->serialized);
    state->serialized = NULL;
    *FMUstate = state;
    return status;
}

static WorkerState *as_state(Instance *instance, fmi2FMUstate s, const char *function) {
    WorkerState *state = (WorkerState *)s;
    if (state == NULL || state->magic != STATE_MAGIC || state->owner != instance) {
        logf_(instance, fmi2Error, "%s: the state given is not one of this instance's", function);
        return NULL;
    }
    return state;
}

API2 fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    FORWARD_IF_IN_PROCESS(fmi2SetFMUstate)(instance->inner, FMUstate);
    WorkerState *state = as_state(instance, FMUstate, "fmi2SetFMUstate");
    if (state == NULL) return fmi2Error;
    forget_outputs(instance);
    begin_request(instance, RNFC_OP_SET_STATE);
    put_u32(&instance->out, state->id);
    return transact(instance, "fmi2SetFMUstate");
}

API2 fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return fmi2Error;
    if (FMUstate == NULL || *FMUstate == NULL) return fmi2OK;
    if (instance->mode == MODE_FORWARD) {
        if (!is_kept_state(instance, *FMUstate)) {
            logf_(instance, fmi2Error, "fmi2FreeFMUstate: the state given is not one of this instance's");
            return fmi2Error;
        }
        drop_state(instance, *FMUstate);
        fmi2Status status = inner.fmi2FreeFMUstate(instance->inner, FMUstate);
        *FMUstate = NULL;
        return status;
    }
    WorkerState *state = as_state(instance, *FMUstate, "fmi2FreeFMUstate");
    if (state == NULL) return fmi2Error;
    fmi2Status status = fmi2OK;
    if (!instance->broken) {
        begin_request(instance, RNFC_OP_FREE_STATE);
        put_u32(&instance->out, state->id);
        status = transact(instance, "fmi2FreeFMUstate");
    }
    drop_state(instance, state);
    free(state->serialized);
    state->magic = 0;
    free(state);
    *FMUstate = NULL;
    return status;
}

static fmi2Status fetch_serialized(Instance *instance, WorkerState *state, const char *function) {
    if (state->serialized != NULL) return fmi2OK;
    begin_request(instance, RNFC_OP_SERIALIZE_STATE);
    put_u32(&instance->out, state->id);
    fmi2Status status = transact(instance, function);
    if (status > fmi2Warning) return status;
    size_t length = instance->in.length - 4;
    state->serialized = malloc(length ? length : 1);
    if (state->serialized == NULL) {
        logf_(instance, fmi2Error, "%s: out of memory (%zu bytes)", function, length);
        return fmi2Error;
    }
    memcpy(state->serialized, instance->in.data + 4, length);
    state->serialized_length = length;
    return status;
}

API2 fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    FORWARD_IF_IN_PROCESS(fmi2SerializedFMUstateSize)(instance->inner, FMUstate, size);
    WorkerState *state = as_state(instance, FMUstate, "fmi2SerializedFMUstateSize");
    if (state == NULL || size == NULL) return fmi2Error;
    fmi2Status status = fetch_serialized(instance, state, "fmi2SerializedFMUstateSize");
    if (status <= fmi2Warning) *size = state->serialized_length;
    return status;
}

API2 fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                        size_t size) {
    FORWARD_IF_IN_PROCESS(fmi2SerializeFMUstate)(instance->inner, FMUstate, serializedState, size);
    WorkerState *state = as_state(instance, FMUstate, "fmi2SerializeFMUstate");
    if (state == NULL) return fmi2Error;
    fmi2Status status = fetch_serialized(instance, state, "fmi2SerializeFMUstate");
    if (status > fmi2Warning) return status;
    if (size < state->serialized_length || (serializedState == NULL && state->serialized_length > 0)) {
        logf_(instance, fmi2Error, "fmi2SerializeFMUstate: the buffer holds %zu bytes, the state needs %zu", size,
              state->serialized_length);
        return fmi2Error;
    }
    memcpy(serializedState, state->serialized, state->serialized_length);
    return status;
}

API2 fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                          fmi2FMUstate *FMUstate) {
    Instance *instance = as_instance(c);
    if (instance == NULL || FMUstate == NULL) return fmi2Error;
    if (!reserve_state_slot(instance)) {
        logf_(instance, fmi2Error, "fmi2DeSerializeFMUstate: out of memory");
        return fmi2Error;
    }
    if (instance->mode == MODE_FORWARD) {
        fmi2FMUstate before = *FMUstate;
        return forwarded_new_state(instance, before,
                                   inner.fmi2DeSerializeFMUstate(instance->inner, serializedState, size, FMUstate),
                                   FMUstate);
    }
    if ((size > 0 && serializedState == NULL) || size > 0x7fffffffu) return fmi2Error;
    begin_request(instance, RNFC_OP_DESERIALIZE_STATE);
    put(&instance->out, serializedState, size);
    fmi2Status status = transact(instance, "fmi2DeSerializeFMUstate");
    if (status > fmi2Warning) return status;
    const unsigned char *data = result_data(instance, 4);
    if (data == NULL) return worker_failed(instance, "fmi2DeSerializeFMUstate", "sent a short reply", 1);
    WorkerState *state = calloc(1, sizeof *state);
    if (state == NULL) {
        logf_(instance, fmi2Error, "fmi2DeSerializeFMUstate: out of memory");
        return fmi2Error;
    }
    state->magic = STATE_MAGIC;
    state->owner = instance;
    memcpy(&state->id, data, 4);
    keep_state(instance, state);
    *FMUstate = state;
    return status;
}

/* --- what the modelDescription does not offer */

API2 fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                               size_t nUnknown, const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                               const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    FORWARD_IF_IN_PROCESS(fmi2GetDirectionalDerivative)(instance->inner, vUnknown_ref, nUnknown, vKnown_ref,
                                                        nKnown, dvKnown, dvUnknown);
    logf_(instance, fmi2Error, "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative=false)");
    return fmi2Error;
}

API2 fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                              const fmi2Integer order[], const fmi2Real value[]) {
    FORWARD_IF_IN_PROCESS(fmi2SetRealInputDerivatives)(instance->inner, vr, nvr, order, value);
    logf_(instance, fmi2Error, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=false)");
    return fmi2Error;
}

API2 fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                               const fmi2Integer order[], fmi2Real value[]) {
    FORWARD_IF_IN_PROCESS(fmi2GetRealOutputDerivatives)(instance->inner, vr, nvr, order, value);
    logf_(instance, fmi2Error, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

/* The status inquiries answer alike in both paths: a kind not provided is fmi2Discard, with a logged
   message (a discard: it always reaches the host), as pythonfmu's wrapper answers in process. Its
   fmi2GetStatus says fmi2Error; this one says fmi2Discard in both paths, FMI 2.0's answer for a
   status that is not available (doStep is synchronous: nothing is ever pending). */
API2 fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return fmi2Error;
    (void)s;
    (void)value;
    logf_(instance, fmi2Discard, "fmi2GetStatus: not provided (doStep is synchronous: nothing is pending)");
    return fmi2Discard;
}

/* in process, once the launcher has stepped (step_in_process), it answers the two inquiries it
   provides, as in the worker path, and forwards the others (pythonfmu's answers, as before; before
   a step, pythonfmu's last successful time is NaN) */
#define STEPPED_HERE(instance) ((instance)->mode == MODE_FORWARD && (instance)->stepped_here)

API2 fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    const Instance *stepped = as_instance(c);
    if (stepped != NULL && STEPPED_HERE(stepped) && s == fmi2LastSuccessfulTime && value != NULL) {
        *value = stepped->last_successful_time;
        return fmi2OK;
    }
    FORWARD_IF_IN_PROCESS(fmi2GetRealStatus)(instance->inner, s, value);
    if (s != fmi2LastSuccessfulTime || value == NULL) {
        logf_(instance, fmi2Discard, "fmi2GetRealStatus: only fmi2LastSuccessfulTime is provided");
        return fmi2Discard;
    }
    *value = instance->last_successful_time;
    return fmi2OK;
}

API2 fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    FORWARD_IF_IN_PROCESS(fmi2GetIntegerStatus)(instance->inner, s, value);
    logf_(instance, fmi2Discard, "fmi2GetIntegerStatus: not provided");
    return fmi2Discard;
}

API2 fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    const Instance *stepped = as_instance(c);
    if (stepped != NULL && STEPPED_HERE(stepped) && s == fmi2Terminated && value != NULL) {
        *value = stepped->terminated ? fmi2True : fmi2False;
        return fmi2OK;
    }
    FORWARD_IF_IN_PROCESS(fmi2GetBooleanStatus)(instance->inner, s, value);
    if (s != fmi2Terminated || value == NULL) {
        logf_(instance, fmi2Discard, "fmi2GetBooleanStatus: only fmi2Terminated is provided");
        return fmi2Discard;
    }
    *value = instance->terminated ? fmi2True : fmi2False;
    return fmi2OK;
}

API2 fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    FORWARD_IF_IN_PROCESS(fmi2GetStringStatus)(instance->inner, s, value);
    logf_(instance, fmi2Discard, "fmi2GetStringStatus: not provided");
    return fmi2Discard;
}

/* ------------------------------------------------------------------ the FMI 3.0 API (RNFC_FMI_VERSION=3) */

#if RNFC_FMI_VERSION == 3

/* the first statement of every fmi3 function that takes an instance: as FORWARD_IF_IN_PROCESS, with
   pythonfmu3's function in process; the worker path that follows calls the internal fmi2 functions */
#define FORWARD3(function)                      \
    Instance *instance = as_instance(c);        \
    if (instance == NULL) return fmi3Error;     \
    if (instance->mode == MODE_FORWARD) return inner.function

EXPORT const char *fmi3GetVersion(void) { return "3.0"; }

EXPORT fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                                fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                                fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                                const fmi3ValueReference requiredIntermediateVariables[],
                                                size_t nRequiredIntermediateVariables,
                                                fmi3InstanceEnvironment instanceEnvironment,
                                                fmi3LogMessageCallback logMessage,
                                                fmi3IntermediateUpdateCallback intermediateUpdate) {
    Instance *instance = calloc(1, sizeof *instance);
    if (instance == NULL) return NULL;
    instance->magic = INSTANCE_MAGIC;
    instance->name = strdup(instanceName != NULL ? instanceName : "");
    instance->environment = instanceEnvironment;
    instance->log3 = logMessage;
    instance->logging_on = loggingOn;
    instance->socket = -1;
    instance->pid = -1;
    instance->owner = getpid();
    (void)intermediateUpdate; /* providesIntermediateUpdate is false: never called */
    char missing[64] = "";
    const char *forced = getenv("RNFC_FMU_OUT_OF_PROCESS");
    int python = forced != NULL && strcmp(forced, "1") == 0 ? 0 : python_host(missing, sizeof missing);
    const char *reason = NULL;
    char because[160];
    if (python == 2) {
        if (load_inner(instance)) {
            reset_wrapper_at_python_exit();
            /* pythonfmu3 logs through forward_logger3 with this instance as its environment, always
               with logging on: message_passes filters, as for the worker */
            instance->inner = inner.fmi3InstantiateCoSimulation(
                instanceName, instantiationToken, resourcePath, visible, fmi3True, eventModeUsed, earlyReturnAllowed,
                requiredIntermediateVariables, nRequiredIntermediateVariables, instance, forward_logger3, NULL);
            if (instance->inner == NULL) {
                free_instance_memory(instance);
                return NULL;
            }
            instance->mode = MODE_FORWARD;
            return instance;
        }
        reason = "pythonfmu3's wrapper could not be loaded";
    } else if (python == 1) {
        snprintf(because, sizeof because, "this Python process cannot import %s", missing);
        reason = because;
    } else if (forced != NULL && strcmp(forced, "1") == 0) {
        reason = "RNFC_FMU_OUT_OF_PROCESS=1";
    }
    instance->mode = MODE_WORKER;
    if (!start_worker(instance, instantiationToken, resourcePath, visible, reason)) {
        free_instance_memory(instance);
        return NULL;
    }
    return instance;
}

EXPORT fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                                 fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                                 fmi3InstanceEnvironment instanceEnvironment,
                                                 fmi3LogMessageCallback logMessage) {
    (void)instanceName, (void)instantiationToken, (void)resourcePath, (void)visible, (void)loggingOn;
    if (logMessage != NULL)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateModelExchange: this FMU supports co-simulation only");
    return NULL;
}

EXPORT fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                                      fmi3String resourcePath, fmi3Boolean visible,
                                                      fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                                      fmi3LogMessageCallback logMessage) {
    (void)instanceName, (void)instantiationToken, (void)resourcePath, (void)visible, (void)loggingOn;
    if (logMessage != NULL)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: this FMU supports co-simulation only");
    return NULL;
}

/* FMI 3.0 too: fmi3FreeInstance frees all memory of the instance, the FMU states not freed included */
EXPORT void fmi3FreeInstance(fmi3Instance c) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return;
    if (instance->mode == MODE_FORWARD) {
        for (size_t i = 0; i < instance->state_count; ++i) {
            fmi3FMUState state = instance->states[i];
            inner.fmi3FreeFMUState(instance->inner, &state);
        }
        instance->state_count = 0;
        inner.fmi3FreeInstance(instance->inner);
        free_instance_memory(instance);
        return;
    }
    fmi2FreeInstance(c); /* the worker path */
}

EXPORT fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean loggingOn, size_t nCategories,
                                      const fmi3String categories[]) {
    return (fmi3Status)fmi2SetDebugLogging(c, loggingOn, nCategories, categories); /* both paths: filtered here */
}

EXPORT fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                              fmi3Float64 startTime, fmi3Boolean stopTimeDefined,
                                              fmi3Float64 stopTime) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return fmi3Error;
    instance->last_successful_time = startTime;
    if (instance->mode == MODE_FORWARD) {
        fmi3Status status = inner.fmi3EnterInitializationMode(instance->inner, toleranceDefined, tolerance, startTime,
                                                              stopTimeDefined, stopTime);
        if (status > fmi3Warning) return status;
        const fmi3ValueReference vr = RNFC_START_TIME_VR;
        fmi3Status started = inner.fmi3SetFloat64(instance->inner, &vr, 1, &startTime, 1);
        return started > status ? started : status;
    }
    fmi2Status status = fmi2SetupExperiment(c, toleranceDefined, tolerance, startTime, stopTimeDefined, stopTime);
    if (status > fmi2Warning) return (fmi3Status)status;
    return (fmi3Status)fmi2EnterInitializationMode(c);
}

EXPORT fmi3Status fmi3ExitInitializationMode(fmi3Instance c) {
    FORWARD3(fmi3ExitInitializationMode)(instance->inner);
    return (fmi3Status)fmi2ExitInitializationMode(c);
}

EXPORT fmi3Status fmi3Terminate(fmi3Instance c) {
    FORWARD3(fmi3Terminate)(instance->inner);
    return (fmi3Status)fmi2Terminate(c);
}

EXPORT fmi3Status fmi3Reset(fmi3Instance c) {
    FORWARD3(fmi3Reset)(instance->inner);
    return (fmi3Status)fmi2Reset(c);
}

/* scalars only: nValues must equal nValueReferences */
static int scalar_values(Instance *instance, size_t nvr, size_t nValues, const char *function) {
    if (nvr == nValues) return 1;
    logf_(instance, fmi2Error, "%s: %zu values for %zu value references; this FMU has scalar variables only",
          function, nValues, nvr);
    return 0;
}

EXPORT fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 values[],
                                 size_t nValues) {
    FORWARD3(fmi3GetFloat64)(instance->inner, vr, nvr, values, nValues);
    if (!scalar_values(instance, nvr, nValues, "fmi3GetFloat64")) return fmi3Error;
    return (fmi3Status)fmi2GetReal(c, vr, nvr, values);
}

EXPORT fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                 const fmi3Float64 values[], size_t nValues) {
    FORWARD3(fmi3SetFloat64)(instance->inner, vr, nvr, values, nValues);
    if (!scalar_values(instance, nvr, nValues, "fmi3SetFloat64")) return fmi3Error;
    return (fmi3Status)fmi2SetReal(c, vr, nvr, values);
}

EXPORT fmi3Status fmi3GetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Int32 values[],
                               size_t nValues) {
    FORWARD3(fmi3GetInt32)(instance->inner, vr, nvr, values, nValues);
    if (!scalar_values(instance, nvr, nValues, "fmi3GetInt32")) return fmi3Error;
    return (fmi3Status)fmi2GetInteger(c, vr, nvr, values);
}

EXPORT fmi3Status fmi3SetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Int32 values[],
                               size_t nValues) {
    FORWARD3(fmi3SetInt32)(instance->inner, vr, nvr, values, nValues);
    if (!scalar_values(instance, nvr, nValues, "fmi3SetInt32")) return fmi3Error;
    return (fmi3Status)fmi2SetInteger(c, vr, nvr, values);
}

/* fmi3Boolean is a bool, the protocol's Booleans are 32-bit ints, as fmi2Boolean */
EXPORT fmi3Status fmi3GetBoolean(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Boolean values[],
                                 size_t nValues) {
    FORWARD3(fmi3GetBoolean)(instance->inner, vr, nvr, values, nValues);
    if (!scalar_values(instance, nvr, nValues, "fmi3GetBoolean") || !check_vrs(instance, vr, nvr, "fmi3GetBoolean"))
        return fmi3Error;
    fmi2Boolean *ints = calloc(nvr ? nvr : 1, sizeof *ints);
    if (ints == NULL) {
        logf_(instance, fmi2Error, "fmi3GetBoolean: out of memory");
        return fmi3Error;
    }
    fmi2Status status = fmi2GetBoolean(c, vr, nvr, ints);
    if (status <= fmi2Warning)
        for (size_t i = 0; i < nvr; ++i) values[i] = ints[i] != 0;
    free(ints);
    return (fmi3Status)status;
}

EXPORT fmi3Status fmi3SetBoolean(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                 const fmi3Boolean values[], size_t nValues) {
    FORWARD3(fmi3SetBoolean)(instance->inner, vr, nvr, values, nValues);
    if (!scalar_values(instance, nvr, nValues, "fmi3SetBoolean") || !check_vrs(instance, vr, nvr, "fmi3SetBoolean"))
        return fmi3Error;
    fmi2Boolean *ints = calloc(nvr ? nvr : 1, sizeof *ints);
    if (ints == NULL) {
        logf_(instance, fmi2Error, "fmi3SetBoolean: out of memory");
        return fmi3Error;
    }
    for (size_t i = 0; i < nvr; ++i) ints[i] = values[i] ? fmi2True : fmi2False;
    fmi2Status status = fmi2SetBoolean(c, vr, nvr, ints);
    free(ints);
    return (fmi3Status)status;
}

EXPORT fmi3Status fmi3GetString(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3String values[],
                                size_t nValues) {
    FORWARD3(fmi3GetString)(instance->inner, vr, nvr, values, nValues);
    if (!scalar_values(instance, nvr, nValues, "fmi3GetString")) return fmi3Error;
    return (fmi3Status)fmi2GetString(c, vr, nvr, values);
}

EXPORT fmi3Status fmi3SetString(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3String values[],
                                size_t nValues) {
    FORWARD3(fmi3SetString)(instance->inner, vr, nvr, values, nValues);
    if (!scalar_values(instance, nvr, nValues, "fmi3SetString")) return fmi3Error;
    return (fmi3Status)fmi2SetString(c, vr, nvr, values);
}

EXPORT fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 currentCommunicationPoint,
                             fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                             fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                             fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return fmi3Error;
    fmi3Status status;
    if (instance->mode == MODE_FORWARD) {
        /* pythonfmu3 0.3.4 writes only lastSuccessfulTime (and terminateSimulation when do_step returns
           an Fmi3StepResult, which ours never does): the other outputs are set here */
        fmi3Float64 last = currentCommunicationPoint;
        fmi3Boolean terminate = fmi3False;
        status = inner.fmi3DoStep(instance->inner, currentCommunicationPoint, communicationStepSize,
                                  noSetFMUStatePriorToCurrentPoint, NULL, &terminate, NULL, &last);
        instance->last_successful_time = last;
    } else {
        status = (fmi3Status)fmi2DoStep(c, currentCommunicationPoint, communicationStepSize,
                                        noSetFMUStatePriorToCurrentPoint);
    }
    /* in both paths: a refused step (fmi3Discard) asks to terminate, at the step's start */
    if (eventHandlingNeeded != NULL) *eventHandlingNeeded = fmi3False;
    if (earlyReturn != NULL) *earlyReturn = fmi3False;
    if (terminateSimulation != NULL) *terminateSimulation = status == fmi3Discard;
    if (lastSuccessfulTime != NULL) *lastSuccessfulTime = instance->last_successful_time;
    return status;
}

/* --- FMU state: in process as in FMI 2.0 (pythonfmu3 makes a new state even for one to update) */

static fmi3Status forwarded_new_state3(Instance *instance, fmi3FMUState before, fmi3Status status,
                                       fmi3FMUState *FMUstate) {
    if (status > fmi3Warning || *FMUstate == NULL || *FMUstate == before) return status;
    if (before != NULL && is_kept_state(instance, before)) {
        drop_state(instance, before);
        inner.fmi3FreeFMUState(instance->inner, &before);
    }
    keep_state(instance, *FMUstate); /* room was reserved before the call */
    return status;
}

EXPORT fmi3Status fmi3GetFMUState(fmi3Instance c, fmi3FMUState *FMUState) {
    Instance *instance = as_instance(c);
    if (instance == NULL || FMUState == NULL) return fmi3Error;
    if (instance->mode == MODE_FORWARD) {
        if (!reserve_state_slot(instance)) {
            logf_(instance, fmi2Error, "fmi3GetFMUState: out of memory");
            return fmi3Error;
        }
        fmi3FMUState before = *FMUState;
        return forwarded_new_state3(instance, before, inner.fmi3GetFMUState(instance->inner, FMUState), FMUState);
    }
    return (fmi3Status)fmi2GetFMUstate(c, FMUState);
}

EXPORT fmi3Status fmi3SetFMUState(fmi3Instance c, fmi3FMUState FMUState) {
    FORWARD3(fmi3SetFMUState)(instance->inner, FMUState);
    return (fmi3Status)fmi2SetFMUstate(c, FMUState);
}

EXPORT fmi3Status fmi3FreeFMUState(fmi3Instance c, fmi3FMUState *FMUState) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return fmi3Error;
    if (FMUState == NULL || *FMUState == NULL) return fmi3OK;
    if (instance->mode == MODE_FORWARD) {
        if (!is_kept_state(instance, *FMUState)) {
            logf_(instance, fmi2Error, "fmi3FreeFMUState: the state given is not one of this instance's");
            return fmi3Error;
        }
        drop_state(instance, *FMUState);
        fmi3Status status = inner.fmi3FreeFMUState(instance->inner, FMUState);
        *FMUState = NULL;
        return status;
    }
    return (fmi3Status)fmi2FreeFMUstate(c, FMUState);
}

EXPORT fmi3Status fmi3SerializedFMUStateSize(fmi3Instance c, fmi3FMUState FMUState, size_t *size) {
    FORWARD3(fmi3SerializedFMUStateSize)(instance->inner, FMUState, size);
    return (fmi3Status)fmi2SerializedFMUstateSize(c, FMUState, size);
}

EXPORT fmi3Status fmi3SerializeFMUState(fmi3Instance c, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                        size_t size) {
    FORWARD3(fmi3SerializeFMUState)(instance->inner, FMUState, serializedState, size);
    return (fmi3Status)fmi2SerializeFMUstate(c, FMUState, (fmi2Byte *)serializedState, size);
}

EXPORT fmi3Status fmi3DeserializeFMUState(fmi3Instance c, const fmi3Byte serializedState[], size_t size,
                                          fmi3FMUState *FMUState) {
    Instance *instance = as_instance(c);
    if (instance == NULL || FMUState == NULL) return fmi3Error;
    if (instance->mode == MODE_FORWARD) {
        if (!reserve_state_slot(instance)) {
            logf_(instance, fmi2Error, "fmi3DeserializeFMUState: out of memory");
            return fmi3Error;
        }
        fmi3FMUState before = *FMUState;
        return forwarded_new_state3(
            instance, before, inner.fmi3DeserializeFMUState(instance->inner, serializedState, size, FMUState),
            FMUState);
    }
    return (fmi3Status)fmi2DeSerializeFMUstate(c, (const fmi2Byte *)serializedState, size, FMUState);
}

/* --- what the modelDescription does not offer: an error with a logged message, in both paths.
   Each takes the instance first; the arguments after it are not read (an unread argument is
   harmless in the x86-64 calling convention), so one body serves every signature. */
#define NOT_PROVIDED(name, why)                                                   \
    EXPORT fmi3Status name(fmi3Instance c) {                                      \
        Instance *instance = as_instance(c);                                      \
        if (instance == NULL) return fmi3Error;                                   \
        logf_(instance, fmi2Error, "%s: not provided (%s)", #name, why);         \
        return fmi3Error;                                                         \
    }
#define ONLY_TYPES "this FMU has Float64, Int32, Boolean and String variables only"
NOT_PROVIDED(fmi3EnterEventMode, "hasEventMode=false")
NOT_PROVIDED(fmi3GetFloat32, ONLY_TYPES)
NOT_PROVIDED(fmi3GetInt8, ONLY_TYPES)
NOT_PROVIDED(fmi3GetUInt8, ONLY_TYPES)
NOT_PROVIDED(fmi3GetInt16, ONLY_TYPES)
NOT_PROVIDED(fmi3GetUInt16, ONLY_TYPES)
NOT_PROVIDED(fmi3GetUInt32, ONLY_TYPES)
NOT_PROVIDED(fmi3GetInt64, ONLY_TYPES)
NOT_PROVIDED(fmi3GetUInt64, ONLY_TYPES)
NOT_PROVIDED(fmi3GetBinary, ONLY_TYPES)
NOT_PROVIDED(fmi3GetClock, ONLY_TYPES)
NOT_PROVIDED(fmi3SetFloat32, ONLY_TYPES)
NOT_PROVIDED(fmi3SetInt8, ONLY_TYPES)
NOT_PROVIDED(fmi3SetUInt8, ONLY_TYPES)
NOT_PROVIDED(fmi3SetInt16, ONLY_TYPES)
NOT_PROVIDED(fmi3SetUInt16, ONLY_TYPES)
NOT_PROVIDED(fmi3SetUInt32, ONLY_TYPES)
NOT_PROVIDED(fmi3SetInt64, ONLY_TYPES)
NOT_PROVIDED(fmi3SetUInt64, ONLY_TYPES)
NOT_PROVIDED(fmi3SetBinary, ONLY_TYPES)
NOT_PROVIDED(fmi3SetClock, ONLY_TYPES)
NOT_PROVIDED(fmi3GetNumberOfVariableDependencies, "the dependencies are in the modelDescription")
NOT_PROVIDED(fmi3GetVariableDependencies, "the dependencies are in the modelDescription")
NOT_PROVIDED(fmi3GetDirectionalDerivative, "providesDirectionalDerivatives=false")
NOT_PROVIDED(fmi3GetAdjointDerivative, "providesAdjointDerivatives=false")
NOT_PROVIDED(fmi3EnterConfigurationMode, "no structural parameters")
NOT_PROVIDED(fmi3ExitConfigurationMode, "no structural parameters")
NOT_PROVIDED(fmi3GetIntervalDecimal, "no clocks")
NOT_PROVIDED(fmi3GetIntervalFraction, "no clocks")
NOT_PROVIDED(fmi3GetShiftDecimal, "no clocks")
NOT_PROVIDED(fmi3GetShiftFraction, "no clocks")
NOT_PROVIDED(fmi3SetIntervalDecimal, "no clocks")
NOT_PROVIDED(fmi3SetIntervalFraction, "no clocks")
NOT_PROVIDED(fmi3SetShiftDecimal, "no clocks")
NOT_PROVIDED(fmi3SetShiftFraction, "no clocks")
NOT_PROVIDED(fmi3EvaluateDiscreteStates, "co-simulation only")
NOT_PROVIDED(fmi3UpdateDiscreteStates, "hasEventMode=false")
NOT_PROVIDED(fmi3EnterContinuousTimeMode, "co-simulation only")
NOT_PROVIDED(fmi3CompletedIntegratorStep, "co-simulation only")
NOT_PROVIDED(fmi3SetTime, "co-simulation only")
NOT_PROVIDED(fmi3SetContinuousStates, "co-simulation only")
NOT_PROVIDED(fmi3GetContinuousStateDerivatives, "co-simulation only")
NOT_PROVIDED(fmi3GetEventIndicators, "co-simulation only")
NOT_PROVIDED(fmi3GetContinuousStates, "co-simulation only")
NOT_PROVIDED(fmi3GetNominalsOfContinuousStates, "co-simulation only")
NOT_PROVIDED(fmi3GetNumberOfEventIndicators, "co-simulation only")
NOT_PROVIDED(fmi3GetNumberOfContinuousStates, "co-simulation only")
NOT_PROVIDED(fmi3EnterStepMode, "hasEventMode=false: the FMU is in step mode after initialisation")
NOT_PROVIDED(fmi3GetOutputDerivatives, "maxOutputDerivativeOrder=0")
NOT_PROVIDED(fmi3ActivateModelPartition, "scheduled execution is not supported")

#endif /* RNFC_FMI_VERSION == 3 */
