/* The binary protocol between the launcher and its Python worker (mirrored in fmu_launcher/worker.py). */
#ifndef RNFC_PROTOCOL_H
#define RNFC_PROTOCOL_H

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
    RNFC_OP_INSTANTIATE = 1,      /* u32 version, u8 visible, u8 logging_on, str name, str resources, str guid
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

#endif
