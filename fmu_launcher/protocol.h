/* The binary protocol between the launcher and its Python worker (mirrored in fmu_launcher/worker.py). */
#ifndef RNFC_PROTOCOL_H
#define RNFC_PROTOCOL_H

#include <stdint.h>

/*
 * All integers and doubles are in the machine's native byte order (both ends run on one machine).
 *
 * Request (launcher -> worker):
 *     u32 op, u32 body_length,
 *     u32 n_pending, u32 vr[n_pending], f64 value[n_pending],   -- buffered fmi2SetReal of inputs
 *     body                                                      -- op-specific, body_length bytes
 * The worker applies the pending inputs (set_real) before the operation itself.
 *
 * Reply (worker -> launcher): frames "u32 kind, u32 length, payload"; zero or more LOG frames
 * (i32 status, u32 category_length, category, message), then one RESULT frame (i32 status, data).
 */

#define RNFC_PROTOCOL_VERSION 1u

#define RNFC_FRAME_RESULT 0u
#define RNFC_FRAME_LOG 1u

enum rnfc_op {
    RNFC_OP_INSTANTIATE = 1,      /* u32 version, u8 visible, u8 logging_on, str name, str resources, str guid,
                                     u8 fmi_version (2 or 3: the face the worker runs)
                                     -> u32 n_vr, u8 kind[n_vr] (RNFC_VR_*) */
    RNFC_OP_SETUP_EXPERIMENT = 2, /* u8 tol_defined, f64 tol, f64 start, u8 stop_defined, f64 stop */
    RNFC_OP_ENTER_INIT = 3,
    RNFC_OP_EXIT_INIT = 4,
    RNFC_OP_TERMINATE = 5,
    RNFC_OP_RESET = 6,
    RNFC_OP_SET_REAL = 7,         /* u32 n, u32 vr[n], f64 v[n] */
    RNFC_OP_GET_REAL = 8,         /* u32 n, u32 vr[n] -> f64 v[n] */
    RNFC_OP_SET_INTEGER = 9,      /* u32 n, u32 vr[n], i32 v[n] */
    RNFC_OP_GET_INTEGER = 10,     /* u32 n, u32 vr[n] -> i32 v[n] */
    RNFC_OP_SET_BOOLEAN = 11,     /* u32 n, u32 vr[n], i32 v[n] */
    RNFC_OP_GET_BOOLEAN = 12,     /* u32 n, u32 vr[n] -> i32 v[n] */
    RNFC_OP_SET_STRING = 13,      /* u32 n, u32 vr[n], (u32 len, bytes)[n] */
    RNFC_OP_GET_STRING = 14,      /* u32 n, u32 vr[n] -> (u32 len, bytes)[n] */
    RNFC_OP_DO_STEP = 15,         /* f64 t, f64 h, u8 no_set_prior, u32 n, u32 vr[n] -> u32 m, f64 v[m] (m = n or 0) */
    RNFC_OP_GET_STATE = 16,       /* u32 id (0: a new state) -> u32 id */
    RNFC_OP_SET_STATE = 17,       /* u32 id */
    RNFC_OP_FREE_STATE = 18,      /* u32 id */
    RNFC_OP_SERIALIZE_STATE = 19, /* u32 id -> bytes */
    RNFC_OP_DESERIALIZE_STATE = 20 /* bytes -> u32 id */
};

/* what the worker says each value reference is (INSTANTIATE reply) */
enum rnfc_vr_kind {
    RNFC_VR_NONE = 0,        /* not a variable, or not a Real */
    RNFC_VR_REAL_INPUT = 1,  /* sets are buffered and travel with the next request */
    RNFC_VR_REAL_OUTPUT = 2, /* values come back with doStep; no direct feedthrough from inputs */
    RNFC_VR_REAL_OTHER = 3   /* parameters, locals: every access is a round trip */
};

/*
 * The in-process boundary (FMI 2.0 build, a Python host; not part of the worker protocol): the
 * launcher keeps the Real inputs the host sets and reads the outputs the last doStep left in the
 * FMU's slave object (fmu_common/fmi_base.py, ProjectSlave) through the host's Python C API, so
 * that a set/step/get loop costs one call into Python per step, the doStep.
 *
 * Handshake, in fmi2Instantiate, in the calling thread and with the GIL held throughout: the
 * launcher puts RNFC_BOUNDARY_OFFER (an int) under RNFC_BOUNDARY_KEY in the thread state's dict
 * (PyThreadState_GetDict); the slave's constructor, finding it, puts itself there instead; after
 * pythonfmu's fmi2Instantiate the launcher takes the entry out again and, if it is a slave, calls
 * slave._launcher_vr_count() -> int n (value references 0 .. n-1), allocates an RnfcBoundary and
 * its arrays, calls slave._attach_launcher_boundary(address) -> True, which fills them, and
 * slave._launcher_input_attribute(vr) -> str for each Real input. A slave without these methods
 * (a plain pythonfmu slave) never sees the offer: it takes the plain forwarded path.
 *
 * Version 2: the attached slave also has _launcher_do_step(t, h) -> True (stepped), False (refused:
 * a discard) or None (do_step's body raised; the slave's next do_step, called by pythonfmu's
 * fmi2DoStep, raises that exception), which the launcher's fmi2DoStep calls in place of
 * pythonfmu's (launcher.c, step_in_process); and _launcher_fill_outputs() -> bool, which computes
 * the outputs of the last step that are computed when first read (None in `_outputs`), for the
 * launcher's fmi2GetReal (launcher.c, outputs_from_slave).
 *
 * The block's addresses are 64-bit integers, so that its mirror in Python (ctypes) is plain.
 */
#define RNFC_BOUNDARY_KEY "rnfc_launcher_boundary"
#define RNFC_BOUNDARY_OFFER 1
#define RNFC_BOUNDARY_MAGIC 0x524e4642u /* "RNFB" */
#define RNFC_BOUNDARY_VERSION 2u

typedef struct {
    uint32_t magic, version; /* the launcher's */
    uint32_t vr_count;       /* the launcher's: entries of each array */
    uint32_t attached;       /* the slave sets 1 when it has filled the arrays */
    uint64_t kind;           /* unsigned char[vr_count], RNFC_VR_* (filled by the slave) */
    uint64_t output_slot;    /* uint32_t[vr_count]: an output's position in the slave's list of
                                outputs, `_outputs` (filled by the slave) */
} RnfcBoundary;

#endif
