/*
 * solenoid_state.h - the STATE v1 and TRUTH v1 Zenoh payloads of protocol v1, for C and C++.
 *
 * PROTOCOL.md section 6 specifies them; solenoid_protocol/payloads.py is the Python side.
 * Both payloads are little-endian with a fixed layout that begins with a u8 layout version.
 * The structs below are that layout with every field naturally aligned, so there is no
 * padding (the _Static_asserts prove it at compile time): on a little-endian machine a
 * payload may be memcpy'd into the struct. solenoid_state_v1_decode() reads the bytes
 * portably on any machine and refuses a wrong version or length, as every consumer must.
 *
 * protocol/c/state_check.c decodes the golden STATE and TRUTH vectors
 * (solenoid_protocol/data/golden_vectors.txt) with this header; tests/protocol checks
 * its offsets and flag bits against payloads.py.
 */
#ifndef SOLENOID_STATE_H
#define SOLENOID_STATE_H

#include <stddef.h>
#include <stdint.h>
#include <string.h>

#ifdef __cplusplus
#define SOLENOID_STATIC_ASSERT(cond, msg) static_assert(cond, msg)
extern "C" {
#else
#define SOLENOID_STATIC_ASSERT(cond, msg) _Static_assert(cond, msg)
#endif

/* f32 fields are IEEE-754 binary32; a C float must be that type for the structs to match. */
SOLENOID_STATIC_ASSERT(sizeof(float) == 4, "float must be IEEE-754 binary32");

/* Return values of the decode functions. */
#define SOLENOID_PAYLOAD_OK 0
#define SOLENOID_PAYLOAD_ERR_LENGTH (-1)  /* payload length differs from the layout's */
#define SOLENOID_PAYLOAD_ERR_VERSION (-2) /* unknown layout version: do not read further */

/* ------------------------------------------------------------------ STATE v1 */
#define SOLENOID_STATE_V1_VERSION 1
#define SOLENOID_STATE_V1_SIZE 64

/* STATE flags (payloads.StateFlags); VALID is set only when no invalidating flag is. */
#define SOLENOID_STATE_FLAG_VALID (1u << 0)          /* the estimate may be used */
#define SOLENOID_STATE_FLAG_OUT_OF_RANGE (1u << 1)   /* inductance or position outside the calibrated range */
#define SOLENOID_STATE_FLAG_ADC_SATURATED (1u << 2)  /* a sample in the window hit the ADC rails */
#define SOLENOID_STATE_FLAG_AFTER_GAP (1u << 3)      /* the window touches lost samples */
#define SOLENOID_STATE_FLAG_STALE (1u << 4)          /* board heartbeat or stream overdue */
#define SOLENOID_STATE_FLAG_IDC_TOO_SMALL (1u << 5)  /* method (a) needs abs(I_dc) above a threshold */
#define SOLENOID_STATE_FLAG_BOARD_FAULT (1u << 6)    /* the board reports an active fault */
#define SOLENOID_STATE_FLAG_WARMUP (1u << 7)         /* estimator not yet converged */
#define SOLENOID_STATE_FLAG_PREDICTED (1u << 8)      /* observer output extrapolated (not invalidating) */
#define SOLENOID_STATE_FLAG_DRIVE_WATCHDOG (1u << 9) /* board watchdog expired, drive forced off (not invalidating) */
#define SOLENOID_STATE_FLAG_NO_ESTIMATE (1u << 10)   /* a number of the estimate is not finite */
#define SOLENOID_STATE_FLAG_CAL_UNUSABLE (1u << 11)  /* calibration unusable: position/force/velocity NaN */
#define SOLENOID_STATE_FLAG_LOW_CARRIER (1u << 12)   /* carrier too small or too noisy for the position bound */
#define SOLENOID_STATE_FLAG_ID_CONFLICT (1u << 13)   /* two boards answer on this node id */

#define SOLENOID_STATE_FLAGS_INVALIDATING                                                              \
    (SOLENOID_STATE_FLAG_OUT_OF_RANGE | SOLENOID_STATE_FLAG_ADC_SATURATED | SOLENOID_STATE_FLAG_AFTER_GAP \
     | SOLENOID_STATE_FLAG_STALE | SOLENOID_STATE_FLAG_IDC_TOO_SMALL | SOLENOID_STATE_FLAG_BOARD_FAULT     \
     | SOLENOID_STATE_FLAG_WARMUP | SOLENOID_STATE_FLAG_NO_ESTIMATE | SOLENOID_STATE_FLAG_CAL_UNUSABLE   \
     | SOLENOID_STATE_FLAG_LOW_CARRIER | SOLENOID_STATE_FLAG_ID_CONFLICT)

/* One estimate of one board. SI units; NaN where a number could not be estimated. */
struct solenoid_state_v1 {
    uint8_t version;       /* layout version, 1 */
    uint8_t reserved;      /* 0 */
    uint16_t flags;        /* SOLENOID_STATE_FLAG_* */
    uint32_t seq;          /* +1 per estimate of this board (wraps); a jump > 1 means lost records */
    int64_t t_ns;          /* host CLOCK_REALTIME ns of the physical instant described */
    uint64_t sample_index; /* board sample index (unwrapped) of that instant */
    float position_m;      /* mover position (gap), 0 = closed */
    float velocity_m_s;
    float force_ext_n;     /* external force, positive toward x = 0 */
    float force_mag_n;
    float inductance_h;
    float resistance_ohm;
    float temperature_c;   /* coil temperature, from the resistance */
    float current_dc_a;
    float voltage_dc_v;
    uint32_t reserved2;    /* 0 */
};

SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, version) == 0, "STATE v1 version offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, reserved) == 1, "STATE v1 reserved offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, flags) == 2, "STATE v1 flags offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, seq) == 4, "STATE v1 seq offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, t_ns) == 8, "STATE v1 t_ns offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, sample_index) == 16, "STATE v1 sample_index offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, position_m) == 24, "STATE v1 position_m offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, velocity_m_s) == 28, "STATE v1 velocity_m_s offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, force_ext_n) == 32, "STATE v1 force_ext_n offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, force_mag_n) == 36, "STATE v1 force_mag_n offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, inductance_h) == 40, "STATE v1 inductance_h offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, resistance_ohm) == 44, "STATE v1 resistance_ohm offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, temperature_c) == 48, "STATE v1 temperature_c offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, current_dc_a) == 52, "STATE v1 current_dc_a offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, voltage_dc_v) == 56, "STATE v1 voltage_dc_v offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_state_v1, reserved2) == 60, "STATE v1 reserved2 offset");
SOLENOID_STATIC_ASSERT(sizeof(struct solenoid_state_v1) == SOLENOID_STATE_V1_SIZE, "STATE v1 size");

/* ------------------------------------------------------------------ TRUTH v1 (simulator ground truth) */
#define SOLENOID_TRUTH_V1_VERSION 1
#define SOLENOID_TRUTH_V1_HEADER_SIZE 24
#define SOLENOID_TRUTH_V1_N_FIELDS 7

/* The arrays after the header, in order: n little-endian f32 each. */
enum solenoid_truth_v1_field {
    SOLENOID_TRUTH_POSITION_M = 0,
    SOLENOID_TRUTH_VELOCITY_M_S = 1,
    SOLENOID_TRUTH_FORCE_EXT_N = 2,
    SOLENOID_TRUTH_FORCE_MAG_N = 3,
    SOLENOID_TRUTH_CURRENT_A = 4,
    SOLENOID_TRUTH_INDUCTANCE_H = 5,
    SOLENOID_TRUTH_TEMPERATURE_C = 6
};

struct solenoid_truth_v1_header {
    uint8_t version;        /* layout version, 1 */
    uint8_t n_fields;       /* number of arrays, 7 */
    uint16_t n;             /* samples in this block */
    uint32_t reserved;      /* 0 */
    int64_t t0_ns;          /* host CLOCK_REALTIME ns of sample 0 */
    uint32_t dt_ns;         /* spacing of the samples */
    uint32_t sample_index0; /* stream sample index of sample 0, modulo 2^32 */
};

SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_truth_v1_header, version) == 0, "TRUTH v1 version offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_truth_v1_header, n_fields) == 1, "TRUTH v1 n_fields offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_truth_v1_header, n) == 2, "TRUTH v1 n offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_truth_v1_header, reserved) == 4, "TRUTH v1 reserved offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_truth_v1_header, t0_ns) == 8, "TRUTH v1 t0_ns offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_truth_v1_header, dt_ns) == 16, "TRUTH v1 dt_ns offset");
SOLENOID_STATIC_ASSERT(offsetof(struct solenoid_truth_v1_header, sample_index0) == 20,
                       "TRUTH v1 sample_index0 offset");
SOLENOID_STATIC_ASSERT(sizeof(struct solenoid_truth_v1_header) == SOLENOID_TRUTH_V1_HEADER_SIZE,
                       "TRUTH v1 header size");

/* ------------------------------------------------------------------ little-endian readers and writers */
static inline uint16_t solenoid_le_u16(const uint8_t *p)
{
    return (uint16_t)(p[0] | (uint16_t)p[1] << 8);
}

static inline uint32_t solenoid_le_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static inline uint64_t solenoid_le_u64(const uint8_t *p)
{
    return (uint64_t)solenoid_le_u32(p) | (uint64_t)solenoid_le_u32(p + 4) << 32;
}

static inline float solenoid_le_f32(const uint8_t *p)
{
    uint32_t bits = solenoid_le_u32(p);
    float v;
    memcpy(&v, &bits, sizeof v); /* the bits as they are: a NaN stays a NaN */
    return v;
}

static inline void solenoid_put_le_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static inline void solenoid_put_le_u64(uint8_t *p, uint64_t v)
{
    solenoid_put_le_u32(p, (uint32_t)v);
    solenoid_put_le_u32(p + 4, (uint32_t)(v >> 32));
}

static inline void solenoid_put_le_f32(uint8_t *p, float v)
{
    uint32_t bits;
    memcpy(&bits, &v, sizeof bits);
    solenoid_put_le_u32(p, bits);
}

/* ------------------------------------------------------------------ STATE v1 */
/* Decode one STATE payload. The version is checked first (a newer layout may be longer). */
static inline int solenoid_state_v1_decode(struct solenoid_state_v1 *out, const uint8_t *buf, size_t len)
{
    if (len < 1) {
        return SOLENOID_PAYLOAD_ERR_LENGTH;
    }
    if (buf[0] != SOLENOID_STATE_V1_VERSION) {
        return SOLENOID_PAYLOAD_ERR_VERSION;
    }
    if (len != SOLENOID_STATE_V1_SIZE) {
        return SOLENOID_PAYLOAD_ERR_LENGTH;
    }
    out->version = buf[0];
    out->reserved = buf[1];
    out->flags = solenoid_le_u16(buf + 2);
    out->seq = solenoid_le_u32(buf + 4);
    out->t_ns = (int64_t)solenoid_le_u64(buf + 8);
    out->sample_index = solenoid_le_u64(buf + 16);
    out->position_m = solenoid_le_f32(buf + 24);
    out->velocity_m_s = solenoid_le_f32(buf + 28);
    out->force_ext_n = solenoid_le_f32(buf + 32);
    out->force_mag_n = solenoid_le_f32(buf + 36);
    out->inductance_h = solenoid_le_f32(buf + 40);
    out->resistance_ohm = solenoid_le_f32(buf + 44);
    out->temperature_c = solenoid_le_f32(buf + 48);
    out->current_dc_a = solenoid_le_f32(buf + 52);
    out->voltage_dc_v = solenoid_le_f32(buf + 56);
    out->reserved2 = solenoid_le_u32(buf + 60);
    return SOLENOID_PAYLOAD_OK;
}

/* Encode one STATE payload into buf[SOLENOID_STATE_V1_SIZE] (version and reserved fields written as 1 and 0). */
static inline void solenoid_state_v1_encode(uint8_t *buf, const struct solenoid_state_v1 *s)
{
    buf[0] = SOLENOID_STATE_V1_VERSION;
    buf[1] = 0;
    buf[2] = (uint8_t)s->flags;
    buf[3] = (uint8_t)(s->flags >> 8);
    solenoid_put_le_u32(buf + 4, s->seq);
    solenoid_put_le_u64(buf + 8, (uint64_t)s->t_ns);
    solenoid_put_le_u64(buf + 16, s->sample_index);
    solenoid_put_le_f32(buf + 24, s->position_m);
    solenoid_put_le_f32(buf + 28, s->velocity_m_s);
    solenoid_put_le_f32(buf + 32, s->force_ext_n);
    solenoid_put_le_f32(buf + 36, s->force_mag_n);
    solenoid_put_le_f32(buf + 40, s->inductance_h);
    solenoid_put_le_f32(buf + 44, s->resistance_ohm);
    solenoid_put_le_f32(buf + 48, s->temperature_c);
    solenoid_put_le_f32(buf + 52, s->current_dc_a);
    solenoid_put_le_f32(buf + 56, s->voltage_dc_v);
    solenoid_put_le_u32(buf + 60, 0);
}

/* A consumer uses an estimate only when VALID is set (VALID is never set with an invalidating flag). */
static inline int solenoid_state_v1_is_valid(const struct solenoid_state_v1 *s)
{
    return (s->flags & SOLENOID_STATE_FLAG_VALID) != 0;
}

/* ------------------------------------------------------------------ TRUTH v1 */
/* Decode a TRUTH header and check that the payload holds exactly its n_fields arrays of n f32. */
static inline int solenoid_truth_v1_decode_header(struct solenoid_truth_v1_header *out, const uint8_t *buf,
                                                  size_t len)
{
    if (len < 1) {
        return SOLENOID_PAYLOAD_ERR_LENGTH;
    }
    if (buf[0] != SOLENOID_TRUTH_V1_VERSION) {
        return SOLENOID_PAYLOAD_ERR_VERSION;
    }
    if (len < SOLENOID_TRUTH_V1_HEADER_SIZE) {
        return SOLENOID_PAYLOAD_ERR_LENGTH;
    }
    out->version = buf[0];
    out->n_fields = buf[1];
    out->n = solenoid_le_u16(buf + 2);
    out->reserved = solenoid_le_u32(buf + 4);
    out->t0_ns = (int64_t)solenoid_le_u64(buf + 8);
    out->dt_ns = solenoid_le_u32(buf + 16);
    out->sample_index0 = solenoid_le_u32(buf + 20);
    if (out->n_fields != SOLENOID_TRUTH_V1_N_FIELDS
        || len != SOLENOID_TRUTH_V1_HEADER_SIZE + (size_t)4 * out->n_fields * out->n) {
        return SOLENOID_PAYLOAD_ERR_LENGTH;
    }
    return SOLENOID_PAYLOAD_OK;
}

/* Sample k of array `field` of a payload whose header decoded OK (k < h->n). */
static inline float solenoid_truth_v1_value(const uint8_t *buf, const struct solenoid_truth_v1_header *h,
                                            enum solenoid_truth_v1_field field, size_t k)
{
    return solenoid_le_f32(buf + SOLENOID_TRUTH_V1_HEADER_SIZE + (size_t)4 * ((size_t)field * h->n + k));
}

#ifdef __cplusplus
}
#endif

#endif /* SOLENOID_STATE_H */
