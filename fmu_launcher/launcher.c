/* The FMU's linux64 binary: FMI 2.0 co-simulation API, forwarded in-process to pythonfmu in a Python host, else to a Python worker process. */
/*
 * Two paths, chosen per instance in fmi2Instantiate:
 *
 * - In a Python host (the process exports Py_IsInitialized and it returns true) that can
 *   import numpy and scipy (pythonfmu itself is bundled in the FMU's resources), every call
 *   goes to pythonfmu's own wrapper library, shipped next to this file as
 *   <modelIdentifier>_pythonfmu.so: the FMU runs in the host's interpreter, exactly as a plain
 *   pythonfmu FMU does.
 * - Otherwise libpython is never loaded into the host. Each instance starts a worker process
 *   (a Python interpreter running resources/rnfc_fmu_worker.py, which runs this FMU's bundled
 *   slave class) and talks to it over a Unix socket pair with the protocol of protocol.h.
 *   fmi2SetReal of inputs is buffered and travels with the next request, and doStep's reply
 *   carries the outputs the host read after the previous step, so a set/step/get loop costs
 *   one round trip per step.
 *
 * The interpreter is the first line of resources/worker-python.txt (written by the build), or
 * the environment variable RNFC_FMU_PYTHON. RNFC_FMU_TIMEOUT (seconds, default 60) bounds the
 * wait for any reply; RNFC_FMU_OUT_OF_PROCESS=1 selects the worker even in a Python host.
 *
 * The worker ends at the end of file on its socket: when the instance is freed, or when the host
 * exits or dies (the kernel closes the host's end). PR_SET_PDEATHSIG is not used: it fires when
 * the *thread* that forked exits, and hosts that instantiate from a thread pool would lose their
 * workers. The sockets are close-on-exec and each worker closes every other descriptor, so no
 * other process keeps a worker's socket open. A worker that ends or stops answering makes the
 * call return fmi2Error with a logged message, never a signal in the host (MSG_NOSIGNAL).
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <limits.h>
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

#define EXPORT __attribute__((visibility("default")))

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

#define DECLARE_POINTER(ret, name, args) ret(*name) args;
static struct {
    FORWARDED_FUNCTIONS(DECLARE_POINTER)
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
} Buffer;

typedef struct Instance {
    uint32_t magic;
    Mode mode;
    fmi2Component inner; /* MODE_FORWARD: pythonfmu's instance */
    char *name;
    fmi2CallbackFunctions callbacks;
    int logging_on;

    /* MODE_WORKER */
    pid_t pid;
    int socket;
    int broken; /* the worker died or stopped answering: every later call fails */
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
    double last_successful_time;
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

static void log_message(Instance *instance, fmi2Status status, const char *category, const char *message) {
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
    if (status < fmi2Warning && (instance == NULL || !instance->logging_on)) return;
    const char *category = status >= fmi2Fatal ? "logStatusFatal"
                         : status == fmi2Error ? "logStatusError"
                         : status == fmi2Warning ? "logStatusWarning" : "logAll";
    log_message(instance, status, category, text);
}

/* ------------------------------------------------------------------ paths */

static const char *own_library_path(void) {
    Dl_info info;
    if (dladdr((void *)&own_library_path, &info) == 0 || info.dli_fname == NULL) return NULL;
    return info.dli_fname;
}

/* fmuResourceLocation (a file URI) -> a path; NULL for other schemes */
static char *path_from_uri(const char *uri) {
    if (uri == NULL || strncmp(uri, "file:", 5) != 0) return NULL;
    const char *p = uri + 5;
    if (strncmp(p, "///", 3) == 0) p += 2;
    else if (strncmp(p, "//localhost/", 12) == 0) p += 11;
    else if (strncmp(p, "//", 2) == 0) return NULL; /* another host */
    char *path = malloc(strlen(p) + 1), *q = path;
    if (path == NULL) return NULL;
    for (; *p; ++p) {
        if (p[0] == '%' && p[1] && p[2]) {
            char hex[3] = {p[1], p[2], 0};
            *q++ = (char)strtol(hex, NULL, 16);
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
    static const char *const modules[] = {"numpy", "scipy", "scipy.integrate"};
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
            strncat(path, "_pythonfmu.so", sizeof path - strlen(path) - 1);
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
                FORWARDED_FUNCTIONS(LOOK_UP)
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
    size_t capacity = buffer->capacity ? buffer->capacity : 256;
    while (capacity < buffer->length + extra) capacity *= 2;
    unsigned char *data = realloc(buffer->data, capacity);
    if (data == NULL) return 0;
    buffer->data = data;
    buffer->capacity = capacity;
    return 1;
}

static void put(Buffer *buffer, const void *data, size_t length) {
    if (!reserve(buffer, length)) return; /* send_request notices: length stays short of the header's */
    memcpy(buffer->data + buffer->length, data, length);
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

static const char *describe_exit(pid_t pid, char *text, size_t size) {
    int status;
    pid_t done = 0;
    /* the socket closed: the worker is exiting; give it a moment to become reapable */
    for (int i = 0; i < 200 && (done = waitpid(pid, &status, WNOHANG)) == 0; ++i) usleep(5000);
    if (done == 0) {
        kill(pid, SIGKILL);
        done = waitpid(pid, &status, 0);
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
            kill(instance->pid, SIGKILL);
            waitpid(instance->pid, NULL, 0);
        } else {
            describe_exit(instance->pid, how, sizeof how);
        }
        logf_(instance, fmi2Error, "%s: the model's worker process (pid %d) %s%s%s; this instance cannot continue",
              function, (int)instance->pid, what, how[0] ? ": " : "", how);
    } else {
        logf_(instance, fmi2Error, "%s: %s", function, what);
    }
    instance->pid = -1;
    if (instance->socket >= 0) close(instance->socket);
    instance->socket = -1;
    instance->broken = 1;
    return fmi2Error;
}

static int send_all(int fd, const unsigned char *data, size_t length) {
    while (length > 0) {
        ssize_t sent = send(fd, data, length, MSG_NOSIGNAL); /* a dead worker must not SIGPIPE the host */
        if (sent < 0) {
            if (errno == EINTR) continue;
            return 0;
        }
        data += sent;
        length -= (size_t)sent;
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

/* start a request: header placeholder and the buffered inputs */
static void begin_request(Instance *instance, uint32_t op) {
    Buffer *out = &instance->out;
    out->length = 0;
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
 * -2 for a malformed reply.
 */
static int receive_reply(Instance *instance, double deadline, fmi2Status *status_out) {
    for (;;) {
        uint32_t header[2];
        int got = receive_all(instance, (unsigned char *)header, sizeof header, deadline);
        if (got == 1) {
            instance->in.length = 0;
            if (header[1] > (1u << 30) || !reserve(&instance->in, (size_t)header[1] + 1)) return -2;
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
            if (instance->logging_on || status >= fmi2Error) {
                char *category = strndup((char *)data + 8, category_length);
                data[length] = '\0'; /* reserve() left room */
                if (category != NULL)
                    log_message(instance, (fmi2Status)status, category, (char *)data + 8 + category_length);
                free(category);
            }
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
    if (out->length < pending_bytes) return worker_failed(instance, function, "out of memory", 0);
    uint32_t body = (uint32_t)(out->length - pending_bytes);
    memcpy(out->data + 4, &body, 4);
    if (!send_all(instance->socket, out->data, out->length))
        return worker_failed(instance, function, "closed its connection", 0);
    /* the inputs are with the worker now */
    instance->pending_count = 0;
    if (++instance->pending_epoch == 0) {
        memset(instance->pending_stamp, 0, sizeof(uint32_t) * instance->vr_count);
        instance->pending_epoch = 1;
    }
    double deadline = monotonic_seconds() + instance->timeout;
    fmi2Status status;
    int got = receive_reply(instance, deadline, &status);
    if (got == 1) return status;
    if (got == 0) return worker_failed(instance, function, "ended unexpectedly", 0);
    if (got == -2) return worker_failed(instance, function, "sent a malformed reply", 1);
    char what[160];
    snprintf(what, sizeof what, "did not answer within %g s (RNFC_FMU_TIMEOUT) and was killed", instance->timeout);
    return worker_failed(instance, function, what, 1);
}

/* the result's data after the status; NULL unless at least `length` bytes are there */
static const unsigned char *result_data(Instance *instance, size_t length) {
    return instance->in.length >= 4 + length ? instance->in.data + 4 : NULL;
}

/* ------------------------------------------------------------------ starting the worker */

static char *python_path(Instance *instance, const char *resources) {
    const char *override = getenv("RNFC_FMU_PYTHON");
    if (override != NULL && override[0] != '\0') return strdup(override);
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
   the host's stderr; its stdout and stderr go to `startup_error` until it has started */
static pid_t spawn_worker(const char *python, const char *script, int socket_end, int startup_error) {
    char *const argv[] = {(char *)python, (char *)script, NULL};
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

static void free_instance_memory(Instance *instance) {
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
    free(instance->out.data);
    free(instance->in.data);
    instance->magic = 0;
    free(instance);
}

static void stop_worker(Instance *instance) {
    if (instance->socket >= 0) close(instance->socket); /* the worker reads end of file and exits */
    instance->socket = -1;
    if (instance->pid > 0) {
        int done = 0;
        for (int i = 0; i < 400 && !done; ++i) { /* up to 2 s, then it is killed */
            pid_t result = waitpid(instance->pid, NULL, WNOHANG);
            if (result == instance->pid || (result < 0 && errno == ECHILD)) done = 1;
            else usleep(i < 20 ? 250 : 5000);
        }
        if (!done) {
            kill(instance->pid, SIGKILL);
            waitpid(instance->pid, NULL, 0);
        }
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
    size_t body = instance->out.length - 12;
    memcpy(instance->out.data + 4, &(uint32_t){(uint32_t)body}, 4);
    if (!send_all(instance->socket, instance->out.data, instance->out.length)) {
        /* fall through to the reply's end of file, which reports the worker's stderr */
    }

    /* wait for the reply while collecting the interpreter's stderr */
    char kept[STDERR_KEPT] = "";
    size_t kept_length = 0;
    double deadline = monotonic_seconds() + instance->timeout;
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
        instance->pid = -1;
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
    if (!ok && instance->pid > 0) stop_worker(instance);
    free(python);
    free(resources);
    return ok;
}

/* ------------------------------------------------------------------ instance plumbing */

static Instance *as_instance(fmi2Component c) {
    Instance *instance = (Instance *)c;
    return instance != NULL && instance->magic == INSTANCE_MAGIC ? instance : NULL;
}

#define WORKER_INSTANCE_OR_FAIL(function)                                                   \
    Instance *instance = as_instance(c);                                                    \
    if (instance == NULL) return fmi2Error;                                                 \
    if (instance->mode == MODE_FORWARD) return inner.function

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

EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }
EXPORT const char *fmi2GetVersion(void) { return "2.0"; }

EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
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
    if (fmuType != fmi2CoSimulation) {
        logf_(instance, fmi2Error, "fmi2Instantiate: this FMU supports co-simulation only");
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
            instance->inner = inner.fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, functions,
                                                    visible, loggingOn);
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

EXPORT void fmi2FreeInstance(fmi2Component c) {
    Instance *instance = as_instance(c);
    if (instance == NULL) return;
    if (instance->mode == MODE_FORWARD) inner.fmi2FreeInstance(instance->inner);
    else stop_worker(instance);
    free_instance_memory(instance);
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                                      const fmi2String categories[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2SetDebugLogging)(instance->inner, loggingOn, nCategories, categories);
    /* the worker sends every message; the launcher filters (errors always pass) */
    instance->logging_on = loggingOn != 0;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                                      fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    WORKER_INSTANCE_OR_FAIL(fmi2SetupExperiment)(instance->inner, toleranceDefined, tolerance, startTime,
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

EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    WORKER_INSTANCE_OR_FAIL(fmi2EnterInitializationMode)(instance->inner);
    return simple_call(instance, RNFC_OP_ENTER_INIT, "fmi2EnterInitializationMode");
}

EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    WORKER_INSTANCE_OR_FAIL(fmi2ExitInitializationMode)(instance->inner);
    return simple_call(instance, RNFC_OP_EXIT_INIT, "fmi2ExitInitializationMode");
}

EXPORT fmi2Status fmi2Terminate(fmi2Component c) {
    WORKER_INSTANCE_OR_FAIL(fmi2Terminate)(instance->inner);
    return simple_call(instance, RNFC_OP_TERMINATE, "fmi2Terminate");
}

EXPORT fmi2Status fmi2Reset(fmi2Component c) {
    WORKER_INSTANCE_OR_FAIL(fmi2Reset)(instance->inner);
    return simple_call(instance, RNFC_OP_RESET, "fmi2Reset");
}

EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetReal)(instance->inner, vr, nvr, value);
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

EXPORT fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2SetReal)(instance->inner, vr, nvr, value);
    if (!check_vrs(instance, vr, nvr, "fmi2SetReal")) return fmi2Error;
    int inputs_only = 1;
    for (size_t i = 0; i < nvr && inputs_only; ++i)
        inputs_only = vr[i] < instance->vr_count && instance->vr_kind[vr[i]] == RNFC_VR_REAL_INPUT;
    if (inputs_only && !instance->broken) {
        /* buffered: they travel with the next request (normally the doStep) */
        for (size_t i = 0; i < nvr; ++i) {
            fmi2ValueReference r = vr[i];
            instance->pending_value[r] = value[i];
            if (instance->pending_stamp[r] != instance->pending_epoch) {
                instance->pending_stamp[r] = instance->pending_epoch;
                instance->pending_list[instance->pending_count++] = r;
            }
        }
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

EXPORT fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetInteger)(instance->inner, vr, nvr, value);
    return get_ints(instance, RNFC_OP_GET_INTEGER, "fmi2GetInteger", vr, nvr, value);
}

EXPORT fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetBoolean)(instance->inner, vr, nvr, value);
    return get_ints(instance, RNFC_OP_GET_BOOLEAN, "fmi2GetBoolean", vr, nvr, value);
}

EXPORT fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                 const fmi2Integer value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2SetInteger)(instance->inner, vr, nvr, value);
    return set_ints(instance, RNFC_OP_SET_INTEGER, "fmi2SetInteger", vr, nvr, value);
}

EXPORT fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                 const fmi2Boolean value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2SetBoolean)(instance->inner, vr, nvr, value);
    return set_ints(instance, RNFC_OP_SET_BOOLEAN, "fmi2SetBoolean", vr, nvr, value);
}

/* strings returned by fmi2GetString stay valid until the next call on the instance (FMI 2.0, 2.1.7) */
EXPORT fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetString)(instance->inner, vr, nvr, value);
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

EXPORT fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2SetString)(instance->inner, vr, nvr, value);
    if (!check_vrs(instance, vr, nvr, "fmi2SetString")) return fmi2Error;
    forget_outputs(instance);
    begin_request(instance, RNFC_OP_SET_STRING);
    put_u32(&instance->out, (uint32_t)nvr);
    put(&instance->out, vr, 4 * nvr);
    for (size_t i = 0; i < nvr; ++i) put_string(&instance->out, value[i]);
    return transact(instance, "fmi2SetString");
}

EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                             fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    WORKER_INSTANCE_OR_FAIL(fmi2DoStep)(instance->inner, currentCommunicationPoint, communicationStepSize,
                                        noSetFMUStatePriorToCurrentPoint);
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
    if (status <= fmi2Warning) {
        instance->last_successful_time = currentCommunicationPoint + communicationStepSize;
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

EXPORT fmi2Status fmi2CancelStep(fmi2Component c) {
    WORKER_INSTANCE_OR_FAIL(fmi2CancelStep)(instance->inner);
    logf_(instance, fmi2Error, "fmi2CancelStep: doStep never returns fmi2Pending here, so there is nothing to cancel");
    return fmi2Error;
}

/* --- FMU state: the state lives in the worker; the host holds a handle */

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetFMUstate)(instance->inner, FMUstate);
    if (FMUstate == NULL) return fmi2Error;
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
        if (state == NULL) return fmi2Error;
        state->magic = STATE_MAGIC;
        state->owner = instance;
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

EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    WORKER_INSTANCE_OR_FAIL(fmi2SetFMUstate)(instance->inner, FMUstate);
    WorkerState *state = as_state(instance, FMUstate, "fmi2SetFMUstate");
    if (state == NULL) return fmi2Error;
    forget_outputs(instance);
    begin_request(instance, RNFC_OP_SET_STATE);
    put_u32(&instance->out, state->id);
    return transact(instance, "fmi2SetFMUstate");
}

EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    WORKER_INSTANCE_OR_FAIL(fmi2FreeFMUstate)(instance->inner, FMUstate);
    if (FMUstate == NULL || *FMUstate == NULL) return fmi2OK;
    WorkerState *state = as_state(instance, *FMUstate, "fmi2FreeFMUstate");
    if (state == NULL) return fmi2Error;
    fmi2Status status = fmi2OK;
    if (!instance->broken) {
        begin_request(instance, RNFC_OP_FREE_STATE);
        put_u32(&instance->out, state->id);
        status = transact(instance, "fmi2FreeFMUstate");
    }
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
    if (state->serialized == NULL) return fmi2Error;
    memcpy(state->serialized, instance->in.data + 4, length);
    state->serialized_length = length;
    return status;
}

EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    WORKER_INSTANCE_OR_FAIL(fmi2SerializedFMUstateSize)(instance->inner, FMUstate, size);
    WorkerState *state = as_state(instance, FMUstate, "fmi2SerializedFMUstateSize");
    if (state == NULL || size == NULL) return fmi2Error;
    fmi2Status status = fetch_serialized(instance, state, "fmi2SerializedFMUstateSize");
    if (status <= fmi2Warning) *size = state->serialized_length;
    return status;
}

EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                        size_t size) {
    WORKER_INSTANCE_OR_FAIL(fmi2SerializeFMUstate)(instance->inner, FMUstate, serializedState, size);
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

EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                          fmi2FMUstate *FMUstate) {
    WORKER_INSTANCE_OR_FAIL(fmi2DeSerializeFMUstate)(instance->inner, serializedState, size, FMUstate);
    if (FMUstate == NULL || (size > 0 && serializedState == NULL) || size > 0x7fffffffu) return fmi2Error;
    begin_request(instance, RNFC_OP_DESERIALIZE_STATE);
    put(&instance->out, serializedState, size);
    fmi2Status status = transact(instance, "fmi2DeSerializeFMUstate");
    if (status > fmi2Warning) return status;
    const unsigned char *data = result_data(instance, 4);
    if (data == NULL) return worker_failed(instance, "fmi2DeSerializeFMUstate", "sent a short reply", 1);
    WorkerState *state = calloc(1, sizeof *state);
    if (state == NULL) return fmi2Error;
    state->magic = STATE_MAGIC;
    state->owner = instance;
    memcpy(&state->id, data, 4);
    *FMUstate = state;
    return status;
}

/* --- what the modelDescription does not offer */

EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                               size_t nUnknown, const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                               const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetDirectionalDerivative)(instance->inner, vUnknown_ref, nUnknown, vKnown_ref,
                                                          nKnown, dvKnown, dvUnknown);
    logf_(instance, fmi2Error, "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative=false)");
    return fmi2Error;
}

EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                              const fmi2Integer order[], const fmi2Real value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2SetRealInputDerivatives)(instance->inner, vr, nvr, order, value);
    logf_(instance, fmi2Error, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=false)");
    return fmi2Error;
}

EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                               const fmi2Integer order[], fmi2Real value[]) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetRealOutputDerivatives)(instance->inner, vr, nvr, order, value);
    logf_(instance, fmi2Error, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

EXPORT fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetStatus)(instance->inner, s, value);
    return fmi2Discard; /* doStep is synchronous: no asynchronous status to report */
}

EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetRealStatus)(instance->inner, s, value);
    if (s != fmi2LastSuccessfulTime || value == NULL) return fmi2Discard;
    *value = instance->last_successful_time;
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetIntegerStatus)(instance->inner, s, value);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetBooleanStatus)(instance->inner, s, value);
    if (s != fmi2Terminated || value == NULL) return fmi2Discard;
    *value = fmi2False;
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    WORKER_INSTANCE_OR_FAIL(fmi2GetStringStatus)(instance->inner, s, value);
    return fmi2Discard;
}
