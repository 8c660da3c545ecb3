/* FMI-LS-BUS 1.0 CAN bus operations: our own serialisers, written from the standard's text
 * (docs 4 "Network Abstraction" and 4.4.1 "CAN"). An operation is a header (OP Code u32,
 * Length u32; Length counts the whole operation, header included) and its arguments, all
 * little-endian and unpadded; Rx_Data / Tx_Data carry zero or more operations back to back.
 * Only classic CAN frames are produced here; FD and XL are recognised and refused. */
#ifndef ARM_LSBUS_H
#define ARM_LSBUS_H

#include <stddef.h>
#include <stdint.h>

#if defined __GNUC__ && __GNUC__ >= 4
#pragma GCC visibility push(hidden)
#endif

#define LSBUS_MIME "application/org.fmi-standard.fmi-ls-bus.can; version=\"1.0.0\""

enum {
    LSBUS_OP_FORMAT_ERROR = 0x01,
    LSBUS_OP_CAN_TRANSMIT = 0x10,
    LSBUS_OP_CAN_FD_TRANSMIT = 0x11,
    LSBUS_OP_CAN_XL_TRANSMIT = 0x12,
    LSBUS_OP_CONFIRM = 0x20,
    LSBUS_OP_ARBITRATION_LOST = 0x30,
    LSBUS_OP_BUS_ERROR = 0x31,
    LSBUS_OP_CONFIGURATION = 0x40,
    LSBUS_OP_STATUS = 0x41,
    LSBUS_OP_WAKEUP = 0x42
};

/* Status values (CAN node state) and Bus Error codes / flags. */
enum { LSBUS_ERROR_ACTIVE = 1, LSBUS_ERROR_PASSIVE = 2, LSBUS_BUS_OFF = 3 };
enum { LSBUS_PRIMARY_ERROR_FLAG = 1, LSBUS_SECONDARY_ERROR_FLAG = 2 };
enum { LSBUS_CAN_BAUDRATE = 1, LSBUS_CAN_FD_BAUDRATE = 2, LSBUS_CAN_XL_BAUDRATE = 3,
       LSBUS_ARBITRATION_LOST_BEHAVIOR = 4 };

/* The fixed parts as the spec's tables lay them out; only their sizes are used (the
 * serialisers below write bytes, so the host's byte order does not matter). */
#pragma pack(push, 1)
typedef struct { uint32_t op; uint32_t length; } LsBusHeader;
typedef struct { LsBusHeader h; uint16_t data_length; } LsBusFormatError;
typedef struct { LsBusHeader h; uint32_t id; uint8_t ide, rtr; uint16_t data_length; } LsBusCanTransmit;
typedef struct { LsBusHeader h; uint32_t id; uint8_t ide, brs, esi; uint16_t data_length; } LsBusCanFdTransmit;
typedef struct { LsBusHeader h; uint32_t id; uint8_t ide, sec, sdt, vcid; uint32_t af;
                 uint16_t data_length; } LsBusCanXlTransmit;
typedef struct { LsBusHeader h; uint32_t id; } LsBusConfirm;
typedef struct { LsBusHeader h; uint32_t id; uint8_t code, flag, is_sender; } LsBusBusError;
typedef struct { LsBusHeader h; uint8_t kind; } LsBusConfiguration;
typedef struct { LsBusHeader h; uint8_t status; } LsBusStatus;
#pragma pack(pop)

#define LSBUS_STATIC_ASSERT(c, m) typedef char lsbus_assert_##m[(c) ? 1 : -1]
/* Length = 8 / 10 + n / 16 + DL / 17 + DL / 22 + DL / 12 / 15 / 9 + param / 9 (the spec's table) */
LSBUS_STATIC_ASSERT(sizeof(LsBusHeader) == 8, header);
LSBUS_STATIC_ASSERT(sizeof(LsBusFormatError) == 10, format_error);
LSBUS_STATIC_ASSERT(sizeof(LsBusCanTransmit) == 16, can_transmit);
LSBUS_STATIC_ASSERT(sizeof(LsBusCanFdTransmit) == 17, can_fd_transmit);
LSBUS_STATIC_ASSERT(sizeof(LsBusCanXlTransmit) == 22, can_xl_transmit);
LSBUS_STATIC_ASSERT(sizeof(LsBusConfirm) == 12, confirm);
LSBUS_STATIC_ASSERT(sizeof(LsBusBusError) == 15, bus_error);
LSBUS_STATIC_ASSERT(sizeof(LsBusConfiguration) == 9, configuration);
LSBUS_STATIC_ASSERT(sizeof(LsBusStatus) == 9, status);

/* A growing byte buffer of operations (Tx_Data). */
typedef struct { uint8_t *p; size_t n, cap; } LsBusBuf;

/* One parsed operation: its code, total length and first byte. */
typedef struct { uint32_t op; uint32_t length; const uint8_t *p; } LsBusOp;

/* The operation at *pos of buf[0..n): 1 (and *pos moves past it), 0 at the end, -1 if
 * what is left is not an operation (shorter than its header, or a Length that does not
 * fit); then op->p and op->length cover the rest, for a Format Error. */
int lsbus_next(const uint8_t *buf, size_t n, size_t *pos, LsBusOp *op);
uint32_t lsbus_u32(const uint8_t *p);
uint16_t lsbus_u16(const uint8_t *p);

/* Append one operation; 0, or -1 out of memory (buf unchanged). */
int lsbus_put_can_transmit(LsBusBuf *b, uint32_t id, int ide, int rtr, const uint8_t *data, uint16_t dl);
int lsbus_put_status(LsBusBuf *b, uint8_t status);
int lsbus_put_format_error(LsBusBuf *b, const uint8_t *data, uint16_t dl);
int lsbus_put_configuration_baudrate(LsBusBuf *b, uint32_t bit_per_s);
void lsbus_free(LsBusBuf *b);

#if defined __GNUC__ && __GNUC__ >= 4
#pragma GCC visibility pop
#endif

#endif
