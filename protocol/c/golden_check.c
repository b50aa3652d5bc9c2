/*
 * Checks the C code cantools generates from solenoid_v1.dbc against the golden
 * vectors (data/golden_vectors.txt, written by protocol/tools/make_golden.py):
 * every vector's payload must unpack to exactly its raw field values, and
 * packing those values must give back exactly its payload. The Python codec is
 * held to the same vectors, so a firmware built on the generated code and the
 * host agree bit for bit.
 *
 * Build (tests/protocol/test_protocol_c.py does this in a temporary directory):
 *   cantools generate_c_source --database-name solenoid_v1 -o GEN solenoid_v1.dbc
 *   python protocol/tools/make_golden.py --c-fields GEN
 *   gcc -std=c11 -Wall -Wextra -Werror -IGEN golden_check.c GEN/solenoid_v1.c -o golden_check
 *   ./golden_check golden_vectors.txt
 *
 * golden_fields.h only lists field names; their C types and offsets come from
 * the generated header via _Generic and offsetof, so no layout is restated here.
 */
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "solenoid_v1.h"
#include "golden_fields.h"

enum kind { K_U8, K_U16, K_U32, K_U64, K_I8, K_I16, K_I32, K_I64, K_F32, K_F64 };

#define KIND_OF(x) _Generic((x), \
    uint8_t: K_U8, uint16_t: K_U16, uint32_t: K_U32, uint64_t: K_U64, \
    int8_t: K_I8, int16_t: K_I16, int32_t: K_I32, int64_t: K_I64, \
    float: K_F32, double: K_F64)

struct field {
    const char *name;
    size_t offset;
    enum kind kind;
};

struct message {
    const char *name;
    uint32_t frame_id;
    size_t length;
    size_t struct_size;
    const struct field *fields;
    size_t n_fields;
    int (*pack)(uint8_t *dst, const void *src, size_t size);
    int (*unpack)(void *dst, const uint8_t *src, size_t size);
};

#define FIELD(msg, sig) \
    { #sig, offsetof(struct solenoid_v1_##msg##_t, sig), KIND_OF(((struct solenoid_v1_##msg##_t *)0)->sig) },

/* Typed wrappers, so the table below can hold one pointer type for every message. */
#define WRAP(msg, NAME, FID, LEN) \
    static int pack_##msg(uint8_t *dst, const void *src, size_t size) \
    { return solenoid_v1_##msg##_pack(dst, (const struct solenoid_v1_##msg##_t *)src, size); } \
    static int unpack_##msg(void *dst, const uint8_t *src, size_t size) \
    { return solenoid_v1_##msg##_unpack((struct solenoid_v1_##msg##_t *)dst, src, size); } \
    static const struct field fields_##msg[] = { GOLDEN_FIELDS_##msg(FIELD) };
GOLDEN_MESSAGES(WRAP)

#define ENTRY(msg, NAME, FID, LEN) \
    { #NAME, FID, LEN, sizeof(struct solenoid_v1_##msg##_t), fields_##msg, \
      sizeof fields_##msg / sizeof fields_##msg[0], pack_##msg, unpack_##msg },
static const struct message messages[] = { GOLDEN_MESSAGES(ENTRY) };
#define N_MESSAGES (sizeof messages / sizeof messages[0])

/* Storage for any message struct, aligned for all of their members. */
typedef union {
    max_align_t align;
    unsigned char bytes[1024];
} any_struct;

static const struct message *find_message(const char *name)
{
    for (size_t k = 0; k < N_MESSAGES; k++) {
        if (strcmp(messages[k].name, name) == 0) {
            return &messages[k];
        }
    }
    return NULL;
}

static const struct field *find_field(const struct message *m, const char *name)
{
    for (size_t k = 0; k < m->n_fields; k++) {
        if (strcmp(m->fields[k].name, name) == 0) {
            return &m->fields[k];
        }
    }
    return NULL;
}

/* The field's value as the golden file states it: an integer, or a float's bits. */
static int64_t get_raw(const void *s, const struct field *f)
{
    const unsigned char *p = (const unsigned char *)s + f->offset;
    switch (f->kind) {
    case K_U8: { uint8_t v; memcpy(&v, p, sizeof v); return v; }
    case K_U16: { uint16_t v; memcpy(&v, p, sizeof v); return v; }
    case K_U32: { uint32_t v; memcpy(&v, p, sizeof v); return v; }
    case K_U64: { uint64_t v; memcpy(&v, p, sizeof v); return (int64_t)v; }
    case K_I8: { int8_t v; memcpy(&v, p, sizeof v); return v; }
    case K_I16: { int16_t v; memcpy(&v, p, sizeof v); return v; }
    case K_I32: { int32_t v; memcpy(&v, p, sizeof v); return v; }
    case K_I64: { int64_t v; memcpy(&v, p, sizeof v); return v; }
    case K_F32: { uint32_t v; memcpy(&v, p, sizeof v); return v; }
    case K_F64: { uint64_t v; memcpy(&v, p, sizeof v); return (int64_t)v; }
    }
    return 0;
}

static void set_raw(void *s, const struct field *f, int64_t raw)
{
    unsigned char *p = (unsigned char *)s + f->offset;
    switch (f->kind) {
    case K_U8: { uint8_t v = (uint8_t)raw; memcpy(p, &v, sizeof v); break; }
    case K_U16: { uint16_t v = (uint16_t)raw; memcpy(p, &v, sizeof v); break; }
    case K_U32: { uint32_t v = (uint32_t)raw; memcpy(p, &v, sizeof v); break; }
    case K_U64: { uint64_t v = (uint64_t)raw; memcpy(p, &v, sizeof v); break; }
    case K_I8: { int8_t v = (int8_t)raw; memcpy(p, &v, sizeof v); break; }
    case K_I16: { int16_t v = (int16_t)raw; memcpy(p, &v, sizeof v); break; }
    case K_I32: { int32_t v = (int32_t)raw; memcpy(p, &v, sizeof v); break; }
    case K_I64: { memcpy(p, &raw, sizeof raw); break; }
    case K_F32: { uint32_t v = (uint32_t)raw; memcpy(p, &v, sizeof v); break; }
    case K_F64: { uint64_t v = (uint64_t)raw; memcpy(p, &v, sizeof v); break; }
    }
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

struct vector {
    int line;
    const struct message *m;
    unsigned long arb_id;
    size_t length;
    uint8_t data[64];
    size_t n_values;
    const struct field *fields[128];
    int64_t raws[128];
};

/* Unpack must reproduce every raw value; pack of those values must reproduce the bytes. */
static int check_vector(const struct vector *v)
{
    int errors = 0;
    const struct message *m = v->m;
    any_struct unpacked, packed;
    uint8_t out[64];

    if ((v->arb_id & ~0x1Ful) != m->frame_id) {
        fprintf(stderr, "line %d: %s: arbitration id 0x%03lX is not 0x%03X | node\n",
                v->line, m->name, v->arb_id, (unsigned)m->frame_id);
        errors++;
    }
    if (v->length != m->length) {
        fprintf(stderr, "line %d: %s: length %zu, generated code says %zu\n", v->line, m->name, v->length,
                m->length);
        return errors + 1;
    }
    memset(&unpacked, 0, sizeof unpacked);
    if (m->unpack(unpacked.bytes, v->data, v->length) != 0) {
        fprintf(stderr, "line %d: %s: unpack failed\n", v->line, m->name);
        return errors + 1;
    }
    memset(&packed, 0, sizeof packed);
    for (size_t k = 0; k < v->n_values; k++) {
        int64_t got = get_raw(unpacked.bytes, v->fields[k]);
        if (got != v->raws[k]) {
            fprintf(stderr, "line %d: %s.%s: unpacked %lld, golden %lld\n", v->line, m->name,
                    v->fields[k]->name, (long long)got, (long long)v->raws[k]);
            errors++;
        }
        set_raw(packed.bytes, v->fields[k], v->raws[k]);
    }
    memset(out, 0xAA, sizeof out); /* so bytes pack leaves untouched would show */
    int n = m->pack(out, packed.bytes, sizeof out);
    if (n != (int)v->length || memcmp(out, v->data, v->length) != 0) {
        fprintf(stderr, "line %d: %s: pack returned %d and bytes that differ from the golden payload\n",
                v->line, m->name, n);
        errors++;
    }
    return errors;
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
    for (size_t k = 0; k < N_MESSAGES; k++) {
        if (messages[k].struct_size > sizeof(any_struct)) {
            fprintf(stderr, "%s: struct larger than the buffer\n", messages[k].name);
            return 2;
        }
    }
    char line[512];
    int line_no = 0, n_vectors = 0, n_values = 0, errors = 0, open = 0, skipping = 0;
    static struct vector v;
    while (fgets(line, sizeof line, fp) != NULL) {
        line_no++;
        line[strcspn(line, "\r\n")] = '\0';
        if (line[0] == '#' || line[0] == '\0') {
            continue;
        }
        char name[128], value[160];
        /* P ... E blocks are Zenoh payload vectors, for state_check.c. */
        if (skipping) {
            skipping = line[0] != 'E';
            continue;
        }
        if (line[0] == 'P' && !open) {
            skipping = 1;
            continue;
        }
        if (line[0] == 'V') {
            char hex[160];
            memset(&v, 0, sizeof v);
            v.line = line_no;
            if (open || sscanf(line, "V %127s %lx %zu %159s", name, &v.arb_id, &v.length, hex) != 4
                || v.length > sizeof v.data || hex_to_bytes(hex, v.data, v.length) != 0
                || (v.m = find_message(name)) == NULL) {
                fprintf(stderr, "line %d: bad vector header: %s\n", line_no, line);
                return 2;
            }
            open = 1;
        } else if (line[0] == 'S' || line[0] == 'F') {
            const struct field *f;
            if (!open || sscanf(line + 1, " %127s %159s", name, value) != 2
                || (f = find_field(v.m, name)) == NULL || v.n_values >= 128) {
                fprintf(stderr, "line %d: bad or unknown field: %s\n", line_no, line);
                return 2;
            }
            if ((line[0] == 'F') != (f->kind == K_F32 || f->kind == K_F64)) {
                fprintf(stderr, "line %d: %s is %s in the generated code\n", line_no, name,
                        line[0] == 'F' ? "not a float" : "a float");
                errors++;
            }
            v.fields[v.n_values] = f;
            v.raws[v.n_values] = (int64_t)strtoll(value, NULL, 0);
            v.n_values++;
        } else if (line[0] == 'E' && open) {
            errors += check_vector(&v);
            n_vectors++;
            n_values += (int)v.n_values;
            open = 0;
        } else {
            fprintf(stderr, "line %d: unexpected: %s\n", line_no, line);
            return 2;
        }
    }
    fclose(fp);
    if (open || skipping || n_vectors == 0) {
        fprintf(stderr, "%s: truncated or empty\n", argv[1]);
        return 2;
    }
    if (errors) {
        fprintf(stderr, "golden_check: %d error(s)\n", errors);
        return 1;
    }
    printf("golden_check: %d vectors, %d fields OK\n", n_vectors, n_values);
    return 0;
}
