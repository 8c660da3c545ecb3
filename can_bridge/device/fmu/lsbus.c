/* FMI-LS-BUS 1.0 CAN operations: serialisers and a parser (see lsbus.h). */
#include <stdlib.h>
#include <string.h>

#include "lsbus.h"

uint32_t lsbus_u32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

uint16_t lsbus_u16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }

static void put32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}

static void put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }

int lsbus_next(const uint8_t *buf, size_t n, size_t *pos, LsBusOp *op) {
    size_t left;
    if (*pos >= n) return 0;
    left = n - *pos;
    op->p = buf + *pos;
    if (left < sizeof(LsBusHeader)) {
        op->op = 0;
        op->length = (uint32_t)left;
        *pos = n;
        return -1;
    }
    op->op = lsbus_u32(op->p);
    op->length = lsbus_u32(op->p + 4);
    if (op->length < sizeof(LsBusHeader) || op->length > left) {
        op->length = (uint32_t)left;   /* no way to find the next operation: the rest is bad */
        *pos = n;
        return -1;
    }
    *pos += op->length;
    return 1;
}

/* Room for `len` more bytes at the end; NULL out of memory. */
static uint8_t *grow(LsBusBuf *b, size_t len) {
    if (b->n + len > b->cap) {
        size_t cap = b->cap ? b->cap : 256;
        uint8_t *p;
        while (cap < b->n + len) cap *= 2;
        p = (uint8_t *)realloc(b->p, cap);
        if (!p) return NULL;
        b->p = p;
        b->cap = cap;
    }
    return b->p + b->n;
}

static uint8_t *header(LsBusBuf *b, uint32_t op, size_t len) {
    uint8_t *p = grow(b, len);
    if (!p) return NULL;
    put32(p, op);
    put32(p + 4, (uint32_t)len);
    b->n += len;
    return p;
}

int lsbus_put_can_transmit(LsBusBuf *b, uint32_t id, int ide, int rtr, const uint8_t *data, uint16_t dl) {
    uint8_t *p = header(b, LSBUS_OP_CAN_TRANSMIT, sizeof(LsBusCanTransmit) + dl);
    if (!p) return -1;
    put32(p + 8, id);
    p[12] = ide ? 1 : 0;
    p[13] = rtr ? 1 : 0;
    put16(p + 14, dl);
    if (dl) memcpy(p + sizeof(LsBusCanTransmit), data, dl);
    return 0;
}

int lsbus_put_status(LsBusBuf *b, uint8_t status) {
    uint8_t *p = header(b, LSBUS_OP_STATUS, sizeof(LsBusStatus));
    if (!p) return -1;
    p[8] = status;
    return 0;
}

int lsbus_put_format_error(LsBusBuf *b, const uint8_t *data, uint16_t dl) {
    uint8_t *p = header(b, LSBUS_OP_FORMAT_ERROR, sizeof(LsBusFormatError) + dl);
    if (!p) return -1;
    put16(p + 8, dl);
    if (dl) memcpy(p + sizeof(LsBusFormatError), data, dl);
    return 0;
}

int lsbus_put_configuration_baudrate(LsBusBuf *b, uint32_t bit_per_s) {
    uint8_t *p = header(b, LSBUS_OP_CONFIGURATION, sizeof(LsBusConfiguration) + 4);
    if (!p) return -1;
    p[8] = LSBUS_CAN_BAUDRATE;
    put32(p + 9, bit_per_s);
    return 0;
}

void lsbus_free(LsBusBuf *b) {
    free(b->p);
    b->p = NULL;
    b->n = b->cap = 0;
}
