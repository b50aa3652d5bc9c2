/*
 * Decodes the golden STATE v1 and TRUTH v1 payloads (the P ... E records of
 * data/golden_vectors.txt, written by protocol/tools/make_golden.py) with
 * solenoid_state.h: every field must decode to exactly its golden raw value (floats
 * compared as bits, so NaN estimates are checked too), encoding the decoded STATE
 * must give back the golden bytes, a wrong version or length must be refused, and on
 * a little-endian machine the bytes memcpy'd into the struct must equal the decode.
 * The Python side (payloads.py) is held to the same vectors.
 *
 * Build (tests/protocol/test_protocol_c.py does this):
 *   cc -std=c11 -Wall -Wextra -Werror -pedantic -Iprotocol/c state_check.c -o state_check
 *   ./state_check golden_vectors.txt
 */
#include <inttypes.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "solenoid_state.h"

enum kind { K_U8, K_U16, K_U32, K_U64, K_I64, K_F32 };

#define KIND_OF(x) _Generic((x), \
    uint8_t: K_U8, uint16_t: K_U16, uint32_t: K_U32, uint64_t: K_U64, int64_t: K_I64, float: K_F32)

struct field {
    const char *name;
    size_t offset;
    enum kind kind;
};

#define STATE_FIELD(f) { #f, offsetof(struct solenoid_state_v1, f), KIND_OF(((struct solenoid_state_v1 *)0)->f) }
static const struct field state_fields[] = {
    STATE_FIELD(version), STATE_FIELD(reserved), STATE_FIELD(flags), STATE_FIELD(seq), STATE_FIELD(t_ns),
    STATE_FIELD(sample_index), STATE_FIELD(position_m), STATE_FIELD(velocity_m_s), STATE_FIELD(force_ext_n),
    STATE_FIELD(force_mag_n), STATE_FIELD(inductance_h), STATE_FIELD(resistance_ohm), STATE_FIELD(temperature_c),
    STATE_FIELD(current_dc_a), STATE_FIELD(voltage_dc_v), STATE_FIELD(reserved2),
};

#define TRUTH_FIELD(f) \
    { #f, offsetof(struct solenoid_truth_v1_header, f), KIND_OF(((struct solenoid_truth_v1_header *)0)->f) }
static const struct field truth_fields[] = {
    TRUTH_FIELD(version), TRUTH_FIELD(n_fields), TRUTH_FIELD(n), TRUTH_FIELD(reserved), TRUTH_FIELD(t0_ns),
    TRUTH_FIELD(dt_ns), TRUTH_FIELD(sample_index0),
};

static const char *truth_arrays[SOLENOID_TRUTH_V1_N_FIELDS] = {
    [SOLENOID_TRUTH_POSITION_M] = "position_m", [SOLENOID_TRUTH_VELOCITY_M_S] = "velocity_m_s",
    [SOLENOID_TRUTH_FORCE_EXT_N] = "force_ext_n", [SOLENOID_TRUTH_FORCE_MAG_N] = "force_mag_n",
    [SOLENOID_TRUTH_CURRENT_A] = "current_a", [SOLENOID_TRUTH_INDUCTANCE_H] = "inductance_h",
    [SOLENOID_TRUTH_TEMPERATURE_C] = "temperature_c",
};

#define N_OF(a) (sizeof(a) / sizeof((a)[0]))

static const struct field *find(const struct field *fields, size_t n, const char *name)
{
    for (size_t k = 0; k < n; k++) {
        if (strcmp(fields[k].name, name) == 0) {
            return &fields[k];
        }
    }
    return NULL;
}

/* A field's value as the golden file states it: an unsigned 64-bit pattern (floats as their bits). */
static uint64_t get_raw(const void *s, const struct field *f)
{
    const unsigned char *p = (const unsigned char *)s + f->offset;
    switch (f->kind) {
    case K_U8: { uint8_t v; memcpy(&v, p, sizeof v); return v; }
    case K_U16: { uint16_t v; memcpy(&v, p, sizeof v); return v; }
    case K_U32: { uint32_t v; memcpy(&v, p, sizeof v); return v; }
    case K_U64: { uint64_t v; memcpy(&v, p, sizeof v); return v; }
    case K_I64: { int64_t v; memcpy(&v, p, sizeof v); return (uint64_t)v; }
    case K_F32: { uint32_t v; memcpy(&v, p, sizeof v); return v; }
    }
    return 0;
}

/* The golden text's integer: decimal (possibly negative, for i64) or 0x hex. */
static uint64_t parse_raw(const char *text)
{
    if (text[0] == '-') {
        return (uint64_t)strtoll(text, NULL, 10);
    }
    return strtoull(text, NULL, 0);
}

static int hex_to_bytes(const char *hex, uint8_t *out, size_t n)
{
    if (strlen(hex) != 2 * n) {
        return -1;
    }
    for (size_t k = 0; k < n; k++) {
        unsigned int b;
        if (sscanf(hex + 2 * k, "%2x", &b) != 1) {
            return -1;
        }
        out[k] = (uint8_t)b;
    }
    return 0;
}

static int host_is_little_endian(void)
{
    const uint16_t one = 1;
    unsigned char first;
    memcpy(&first, &one, 1);
    return first == 1;
}

struct record {
    int line;
    int is_state; /* else TRUTH */
    size_t length;
    uint8_t data[4096];
    struct solenoid_state_v1 state;
    struct solenoid_truth_v1_header truth;
    int n_values;
};

static int begin(struct record *r, const char *kind, const char *hex)
{
    r->is_state = strcmp(kind, "STATE") == 0;
    if (!r->is_state && strcmp(kind, "TRUTH") != 0) {
        return -1;
    }
    if (r->length > sizeof r->data || hex_to_bytes(hex, r->data, r->length) != 0) {
        return -1;
    }
    int errors = 0;
    uint8_t copy[sizeof r->data];
    memcpy(copy, r->data, r->length);
    if (r->is_state) {
        int rc = solenoid_state_v1_decode(&r->state, r->data, r->length);
        if (rc != SOLENOID_PAYLOAD_OK) {
            fprintf(stderr, "line %d: STATE: decode returned %d\n", r->line, rc);
            return 1;
        }
        /* a wrong version or length is refused, never read */
        copy[0] = 2;
        if (solenoid_state_v1_decode(&(struct solenoid_state_v1){0}, copy, r->length) != SOLENOID_PAYLOAD_ERR_VERSION
            || solenoid_state_v1_decode(&(struct solenoid_state_v1){0}, r->data, r->length - 1)
                   != SOLENOID_PAYLOAD_ERR_LENGTH) {
            fprintf(stderr, "line %d: STATE: a wrong version or length was not refused\n", r->line);
            errors++;
        }
        uint8_t again[SOLENOID_STATE_V1_SIZE];
        solenoid_state_v1_encode(again, &r->state);
        if (memcmp(again, r->data, SOLENOID_STATE_V1_SIZE) != 0) {
            fprintf(stderr, "line %d: STATE: encoding the decoded values does not give the golden bytes\n", r->line);
            errors++;
        }
        if (host_is_little_endian()) {
            struct solenoid_state_v1 raw;
            memcpy(&raw, r->data, sizeof raw); /* no padding: the struct is the wire layout */
            if (memcmp(&raw, &r->state, sizeof raw) != 0) {
                fprintf(stderr, "line %d: STATE: memcpy into the struct differs from the decode\n", r->line);
                errors++;
            }
        }
    } else {
        int rc = solenoid_truth_v1_decode_header(&r->truth, r->data, r->length);
        if (rc != SOLENOID_PAYLOAD_OK) {
            fprintf(stderr, "line %d: TRUTH: decode returned %d\n", r->line, rc);
            return 1;
        }
        copy[0] = 2;
        if (solenoid_truth_v1_decode_header(&(struct solenoid_truth_v1_header){0}, copy, r->length)
                != SOLENOID_PAYLOAD_ERR_VERSION
            || solenoid_truth_v1_decode_header(&(struct solenoid_truth_v1_header){0}, r->data, r->length - 1)
                   != SOLENOID_PAYLOAD_ERR_LENGTH) {
            fprintf(stderr, "line %d: TRUTH: a wrong version or length was not refused\n", r->line);
            errors++;
        }
    }
    return errors;
}

static int check_scalar(struct record *r, const char *name, const char *value, int is_float)
{
    const struct field *f = r->is_state ? find(state_fields, N_OF(state_fields), name)
                                        : find(truth_fields, N_OF(truth_fields), name);
    if (f == NULL) {
        fprintf(stderr, "line %d: unknown field %s\n", r->line, name);
        return 1;
    }
    if (is_float != (f->kind == K_F32)) {
        fprintf(stderr, "line %d: %s is %s in solenoid_state.h\n", r->line, name, is_float ? "not a float" : "a float");
        return 1;
    }
    uint64_t want = parse_raw(value);
    uint64_t got = get_raw(r->is_state ? (const void *)&r->state : (const void *)&r->truth, f);
    if (f->kind == K_I64) { /* compare as the signed value the text states */
        want = (uint64_t)(int64_t)want;
    }
    if (got != want) {
        fprintf(stderr, "line %d: %s: decoded 0x%" PRIX64 ", golden 0x%" PRIX64 "\n", r->line, name, got, want);
        return 1;
    }
    r->n_values++;
    return 0;
}

static int check_array(struct record *r, char *rest)
{
    char name[64];
    unsigned long n;
    int used;
    if (r->is_state || sscanf(rest, " %63s %lu%n", name, &n, &used) != 2) {
        fprintf(stderr, "line %d: bad array record\n", r->line);
        return 1;
    }
    int field = -1;
    for (int k = 0; k < SOLENOID_TRUTH_V1_N_FIELDS; k++) {
        if (strcmp(truth_arrays[k], name) == 0) {
            field = k;
        }
    }
    if (field < 0 || n != r->truth.n) {
        fprintf(stderr, "line %d: array %s (%lu values) does not match the header (n = %u)\n", r->line, name, n,
                (unsigned)r->truth.n);
        return 1;
    }
    char *p = rest + used;
    for (unsigned long k = 0; k < n; k++) {
        char *end;
        uint32_t want = (uint32_t)strtoul(p, &end, 0);
        if (end == p) {
            fprintf(stderr, "line %d: %s: missing value %lu\n", r->line, name, k);
            return 1;
        }
        p = end;
        float v = solenoid_truth_v1_value(r->data, &r->truth, (enum solenoid_truth_v1_field)field, k);
        uint32_t got;
        memcpy(&got, &v, sizeof got);
        if (got != want) {
            fprintf(stderr, "line %d: %s[%lu]: decoded 0x%08" PRIX32 ", golden 0x%08" PRIX32 "\n", r->line, name, k,
                    got, want);
            return 1;
        }
        r->n_values++;
    }
    return 0;
}

int main(int argc, char **argv)
{
    if (argc != 2) {
        fprintf(stderr, "usage: %s golden_vectors.txt\n", argv[0]);
        return 2;
    }
    FILE *fp = fopen(argv[1], "r");
    if (fp == NULL) {
        perror(argv[1]);
        return 2;
    }
    static char line[8192];
    static struct record r;
    int line_no = 0, open = 0, in_frame = 0, errors = 0, n_state = 0, n_truth = 0, n_values = 0;
    while (fgets(line, sizeof line, fp) != NULL) {
        line_no++;
        line[strcspn(line, "\r\n")] = '\0';
        if (line[0] == '#' || line[0] == '\0') {
            continue;
        }
        /* V ... E blocks are CAN frame vectors, for golden_check.c. */
        if (in_frame) {
            in_frame = line[0] != 'E';
            continue;
        }
        if (line[0] == 'V' && !open) {
            in_frame = 1;
            continue;
        }
        char kind[16], name[64], value[64];
        static char hex[8192];
        if (line[0] == 'P' && !open) {
            memset(&r, 0, sizeof r);
            r.line = line_no;
            int rc;
            if (sscanf(line, "P %15s %zu %8191s", kind, &r.length, hex) != 3 || (rc = begin(&r, kind, hex)) < 0) {
                fprintf(stderr, "line %d: bad payload header: %s\n", line_no, line);
                return 2;
            }
            errors += rc;
            open = 1;
        } else if ((line[0] == 'S' || line[0] == 'F') && open) {
            if (sscanf(line + 1, " %63s %63s", name, value) != 2) {
                fprintf(stderr, "line %d: bad field: %s\n", line_no, line);
                return 2;
            }
            r.line = line_no;
            errors += check_scalar(&r, name, value, line[0] == 'F');
        } else if (line[0] == 'A' && open) {
            r.line = line_no;
            errors += check_array(&r, line + 1);
        } else if (line[0] == 'E' && open) {
            open = 0;
            n_values += r.n_values;
            if (r.is_state) {
                n_state++;
            } else {
                n_truth++;
            }
        } else {
            fprintf(stderr, "line %d: unexpected: %s\n", line_no, line);
            return 2;
        }
    }
    fclose(fp);
    if (open || in_frame || n_state == 0 || n_truth == 0) {
        fprintf(stderr, "%s: truncated, or without STATE and TRUTH vectors\n", argv[1]);
        return 2;
    }
    if (errors) {
        fprintf(stderr, "state_check: %d error(s)\n", errors);
        return 1;
    }
    printf("state_check: %d STATE and %d TRUTH payloads, %d values OK\n", n_state, n_truth, n_values);
    return 0;
}
