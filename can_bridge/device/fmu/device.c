/* The stand-in arm's devices in C: what can_bridge/device/plant_node.py, plant_services.py
 * and cia402.py do, with canopen's LocalNode (SDO server, NMT slave, heartbeat producer)
 * and python-can's cyclic heartbeat task folded in, so that every frame matches the Python
 * stand-in's (tests/device/test_device_c.py). Names follow the Python code where it helps
 * to compare the two. The object dictionaries come from od_tables.h, generated from
 * can_bridge/wire/od.py by python -m can_bridge.device.od_c. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "device.h"
#include "od_tables.h"

#define OD_MAX_N (OD_DRIVE_N > OD_BENCH_N ? (OD_DRIVE_N > OD_ENCODER_N ? OD_DRIVE_N : OD_ENCODER_N) \
                  : (OD_BENCH_N > OD_ENCODER_N ? OD_BENCH_N : OD_ENCODER_N))

#define N_NODES 7
#define N_DRIVES 3
#define STORE_MAX 8        /* bytes kept per written object (number types) */
#define SDO_BUF_MAX 1024   /* segmented transfers: the largest object is 48 bytes */
#define EMCY_MAX 16
#define PI 3.14159265358979323846          /* rounds to math.pi */
#define COUNT (2.0 * PI / CO_COUNTS_PER_REV)   /* codec.COUNT, rad per encoder count */

enum { KIND_DRIVE, KIND_ENCODER, KIND_BENCH };

/* canopen's SDO constants (canopen/sdo/constants.py) */
#define SDO_TOGGLE 0x10
#define SDO_ABORT_GENERAL 0x08000000u       /* canopen's answer to any other exception */
#define SDO_ABORT_RESOURCE 0x060A0023u      /* LocalNode.get_data: no value at all */

static const int NODE_ID[N_NODES] = {1, 2, 3, 0x11, 0x12, 0x13, CO_BENCH_NODE};

/* slots: encoders 0-2, truth 3-5, drives 6-8 (plant_node._ORDERS) */
static const int ORDERS[3][9] = {{6, 7, 8, 0, 1, 2, 3, 4, 5},
                                 {0, 1, 2, 3, 4, 5, 6, 7, 8},
                                 {0, 6, 1, 7, 2, 8, 3, 4, 5}};

typedef struct {        /* plant_services.PdoChannel */
    uint32_t base, flags, entries[2];
    int type, count, valid, tx;
} Pdo;

typedef struct {        /* cia402.Drive402 + plant_node._DriveIO */
    int state, mode, bit7, internal_limit;
    uint16_t fault_code;
    int latched, pending, has_rx, rx_cw, rx_target, fresh, armed, consecutive_missed, applied, commanded;
    uint32_t missed, rpdo_rx;
    int max_torque;
    uint32_t cycle_us;
    int hb_node, hb_ms;
    Pdo rpdo, tpdo;
    uint32_t history[OD_ERROR_HISTORY_DEPTH];
    int n_history;
} Drive;

typedef struct {
    int id, kind;
    const OdEntry *od;
    int n_od;
    int nmt_raw;        /* canopen's NmtSlave._state (SDO guard, heartbeat data) */
    int nmt;            /* PlantNode.nmt_state[n] (PDOs, EMCY) */
    int8_t stored_len[OD_MAX_N];   /* LocalNode.data_store: -1 nothing written */
    uint8_t stored[OD_MAX_N][STORE_MAX];
    int hb_on;          /* heartbeat producer: frames at hb_start + n hb_period */
    double hb_start, hb_period;
    long hb_n;
    int sdo_started;    /* SdoServer._index is not None */
    uint16_t sdo_index;
    uint8_t sdo_sub;
    int buf_none, toggle;
    size_t buf_len, buf_pos;
    uint8_t buf[SDO_BUF_MAX];
} Node;

typedef struct { int node; uint16_t code; uint8_t reg; uint8_t data[5]; } Emcy;

struct Device {
    DeviceConfig cfg;
    ArmConst arm, arm_next;
    Node nodes[N_NODES];
    Drive drives[N_DRIVES];
    double x[ARM_NX], x_reset[ARM_NX], x0[ARM_NX], tau[ARM_NU];
    int fresh, fmu_broken, dead;
    uint32_t k;
    int counter;
    int truth_stream, delayed;
    int sync_armed, have_hb;
    double last_sync, last_hb, wd_at, now;
    uint8_t enc[3][4];
    int have_enc;
    uint32_t stat_rpdo, stat_bad;
    Emcy emcy[EMCY_MAX];
    int n_emcy;
    DeviceFaults inj;
    int injected;                  /* bit i: drive i faulted by its fault input this SYNC */
    DeviceFrame *q;
    size_t q_head, q_len, q_cap;
};

/* ---- frames out --------------------------------------------------------------------- */

static void put(Device *d, uint32_t id, const uint8_t *data, int len) {
    DeviceFrame *f;
    if (d->q_head + d->q_len == d->q_cap) {
        if (d->q_head > 0) {   /* compact before growing */
            memmove(d->q, d->q + d->q_head, d->q_len * sizeof(*d->q));
            d->q_head = 0;
        } else {
            size_t cap = d->q_cap ? 2 * d->q_cap : 64;
            DeviceFrame *q = realloc(d->q, cap * sizeof(*q));
            if (!q) return;    /* out of memory: the frame is lost, as on a full bus queue */
            d->q = q;
            d->q_cap = cap;
        }
    }
    f = &d->q[d->q_head + d->q_len++];
    f->id = id;
    f->len = (uint8_t)len;
    memset(f->data, 0, sizeof(f->data));
    if (len) memcpy(f->data, data, (size_t)len);
}

static void le16(uint8_t *p, uint32_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void le32(uint8_t *p, uint32_t v) { le16(p, v); le16(p + 2, v >> 16); }
static uint32_t rd16(const uint8_t *p) { return (uint32_t)p[0] | (uint32_t)p[1] << 8; }
static uint32_t rd32(const uint8_t *p) { return rd16(p) | rd16(p + 2) << 16; }

/* ---- CiA 402 state machine (cia402.py) ---------------------------------------------- */

static void sm_boot(Drive *r) {
    r->state = CIA402_SWITCH_ON_DISABLED;
    r->mode = 0;
    r->fault_code = 0;
    r->bit7 = 0;
    r->internal_limit = 0;
}

static int torque_enabled(const Drive *r) {
    return r->state == CIA402_OPERATION_ENABLED && r->mode == CIA402_MODE_CST;
}

static uint16_t statusword(const Drive *r) {
    static const uint16_t pattern[8] = {
        CIA402_PATTERN_NOT_READY_TO_SWITCH_ON, CIA402_PATTERN_SWITCH_ON_DISABLED,
        CIA402_PATTERN_READY_TO_SWITCH_ON, CIA402_PATTERN_SWITCHED_ON,
        CIA402_PATTERN_OPERATION_ENABLED, CIA402_PATTERN_QUICK_STOP_ACTIVE,
        CIA402_PATTERN_FAULT_REACTION_ACTIVE, CIA402_PATTERN_FAULT};
    uint16_t sw = pattern[r->state] | CIA402_SW_REMOTE;
    if (torque_enabled(r)) {
        sw |= CIA402_SW_FOLLOWS_COMMAND;
        if (r->internal_limit) sw |= CIA402_SW_INTERNAL_LIMIT;
    }
    return sw;
}

static int sm_holds(const Drive *r, int cw) {
    return cw == CIA402_CW_ENABLE_OPERATION && r->state == CIA402_OPERATION_ENABLED && !r->bit7;
}

/* Drive402.controlword; returns 1 for a fault reset (transition 15), else 0. */
static int sm_controlword(Drive *r, int cw) {
    int rising7 = (cw & 0x80) && !r->bit7, s = r->state;
    r->bit7 = (cw & 0x80) != 0;
    if (cw & 0x80) {
        if (rising7 && s == CIA402_FAULT) {
            r->state = CIA402_SWITCH_ON_DISABLED;
            r->fault_code = 0;
            return 1;
        }
        return 0;
    }
    if (s == CIA402_FAULT || s == CIA402_FAULT_REACTION_ACTIVE || s == CIA402_NOT_READY_TO_SWITCH_ON)
        return 0;
    if ((cw & 0x02) == 0) {                         /* disable voltage */
        if (s == CIA402_READY_TO_SWITCH_ON || s == CIA402_SWITCHED_ON ||
            s == CIA402_OPERATION_ENABLED || s == CIA402_QUICK_STOP_ACTIVE)
            r->state = CIA402_SWITCH_ON_DISABLED;
    } else if ((cw & 0x06) == 0x02) {               /* quick stop */
        if (s == CIA402_READY_TO_SWITCH_ON || s == CIA402_SWITCHED_ON)
            r->state = CIA402_SWITCH_ON_DISABLED;
        else if (s == CIA402_OPERATION_ENABLED)
            r->state = CIA402_QUICK_STOP_ACTIVE;
    } else if ((cw & 0x07) == 0x06) {               /* shutdown */
        if (s == CIA402_SWITCH_ON_DISABLED || s == CIA402_SWITCHED_ON || s == CIA402_OPERATION_ENABLED)
            r->state = CIA402_READY_TO_SWITCH_ON;
    } else if ((cw & 0x0F) == 0x07) {               /* switch on / disable operation */
        if (s == CIA402_READY_TO_SWITCH_ON || s == CIA402_OPERATION_ENABLED)
            r->state = CIA402_SWITCHED_ON;
    } else if ((cw & 0x0F) == 0x0F) {               /* enable operation */
        if (s == CIA402_READY_TO_SWITCH_ON || s == CIA402_SWITCHED_ON || s == CIA402_QUICK_STOP_ACTIVE)
            r->state = CIA402_OPERATION_ENABLED;
    }
    return 0;
}

/* ---- drive I/O (plant_node._DriveIO) ------------------------------------------------- */

static void pdo_init(Pdo *p, uint32_t base, uint32_t e0, uint32_t e1, uint32_t flags, int tx) {
    p->base = base;
    p->flags = flags;
    p->type = OD_SYNC_EVERY;
    p->entries[0] = e0;
    p->entries[1] = e1;
    p->count = 2;
    p->valid = 1;
    p->tx = tx;
}

static void boot_communication(Drive *r) {
    r->cycle_us = 0;
    r->hb_node = 0;
    r->hb_ms = 0;
    pdo_init(&r->rpdo, CO_RPDO1_BASE, OD_RPDO1_LAYOUT_0, OD_RPDO1_LAYOUT_1, 0, 0);
    pdo_init(&r->tpdo, CO_TPDO1_BASE, OD_TPDO1_LAYOUT_0, OD_TPDO1_LAYOUT_1, OD_PDO_NO_RTR, 1);
    r->n_history = 0;
}

static void drive_clear(Drive *r) {
    r->latched = r->pending = 0;
    r->has_rx = 0;
    r->fresh = r->armed = 0;
    r->consecutive_missed = 0;
    r->applied = 0;
}

static int any_enabled(const Device *d) {
    int i;
    for (i = 0; i < N_DRIVES; i++)
        if (d->drives[i].state == CIA402_OPERATION_ENABLED) return 1;
    return 0;
}

static double sync_limit(const Device *d, const Drive *r) {
    if (r->cycle_us > 0) return (double)((int64_t)d->cfg.sync_loss_cycles * r->cycle_us) * 1e-6;
    return d->cfg.sync_timeout;
}

/* PlantNode._arm_watchdogs: called where the Python calls it (the deadline may go stale,
 * and a stale deadline runs a watchdog pass that clears sync_armed, as there). */
static void arm_watchdogs(Device *d) {
    double t = INFINITY, v;
    int i;
    for (i = 0; i < N_DRIVES; i++) {
        const Drive *r = &d->drives[i];
        if (r->state != CIA402_OPERATION_ENABLED) continue;
        if (d->sync_armed) {
            v = d->last_sync + sync_limit(d, r);
            if (v < t) t = v;
        }
        if (r->hb_ms > 0 && r->hb_node == CO_MASTER_NODE && d->have_hb) {
            v = d->last_hb + r->hb_ms * 1e-3;
            if (v < t) t = v;
        }
    }
    d->wd_at = t;
}

static uint8_t error_register(uint32_t code) {
    if (code == 0) return 0;
    return (uint8_t)(0x01 | ((code >> 12) == 0x8 ? 0x10 : 0));
}

static void queue_emcy(Device *d, int node, uint16_t code, uint8_t reg, const char *why) {
    Emcy *e;
    size_t n;
    if (d->n_emcy == EMCY_MAX) return;
    e = &d->emcy[d->n_emcy++];
    e->node = node;
    e->code = code;
    e->reg = reg;
    memset(e->data, 0, sizeof(e->data));
    n = strlen(why);
    memcpy(e->data, why, n < 5 ? n : 5);    /* why.encode()[:5] */
}

static Node *node_of(Device *d, int id) {
    int i;
    for (i = 0; i < N_NODES; i++)
        if (d->nodes[i].id == id) return &d->nodes[i];
    return NULL;
}

static void flush_emcy(Device *d) {
    int i;
    for (i = 0; i < d->n_emcy; i++) {
        const Emcy *e = &d->emcy[i];
        uint8_t b[8];
        if (node_of(d, e->node)->nmt == CO_NMT_STOPPED) continue;   /* CiA 301: none in Stopped */
        le16(b, e->code);
        b[2] = e->reg;
        memcpy(b + 3, e->data, 5);
        put(d, CO_EMCY_BASE + (uint32_t)e->node, b, 8);
    }
    d->n_emcy = 0;
}

static void fault_(Device *d, int i, uint16_t code, const char *why, int emcy) {
    Drive *r = &d->drives[i];
    if (r->state == CIA402_FAULT) return;
    r->fault_code = code;
    r->state = CIA402_FAULT;
    drive_clear(r);
    memmove(r->history + 1, r->history, (OD_ERROR_HISTORY_DEPTH - 1) * sizeof(r->history[0]));
    r->history[0] = code;
    if (r->n_history < OD_ERROR_HISTORY_DEPTH) r->n_history++;
    if (emcy) queue_emcy(d, NODE_ID[i], code, error_register(code), why);
}

static void fault(Device *d, int i, uint16_t code, const char *why) { fault_(d, i, code, why, 1); }

static void controlword(Device *d, int i, int cw) {
    Drive *r = &d->drives[i];
    int was_enabled = r->state == CIA402_OPERATION_ENABLED;
    if (sm_controlword(r, cw)) queue_emcy(d, NODE_ID[i], 0x0000, 0x00, "");   /* error reset */
    if (r->state != CIA402_OPERATION_ENABLED) {
        r->latched = r->pending = 0;
        r->applied = 0;
        r->armed = 0;
        r->consecutive_missed = 0;
        if (!any_enabled(d)) d->sync_armed = 0;
    } else if (!was_enabled) {
        drive_clear(r);
    }
    arm_watchdogs(d);
}

/* ---- physics (fmi3_glue.c: fmi3Reset + initialisation, fmi3DoStep) ------------------- */

static int fmu_reset(Device *d) {
    double xdot[ARM_NX], u[ARM_NU] = {0.0, 0.0, 0.0};
    d->arm = d->arm_next;
    if (arm_derivatives(&d->arm, d->x0, u, xdot)) {   /* fmi3ExitInitializationMode refuses */
        d->fmu_broken = 1;
        return -1;
    }
    d->fmu_broken = 0;
    memcpy(d->x, d->x0, sizeof(d->x));
    return 0;
}

static int fmu_step(Device *d, const double u[ARM_NU]) {
    double x[ARM_NX];
    long long n = llround(d->cfg.period / ARM_INTERNAL_STEP);
    int j;
    if (d->fmu_broken) return -1;
    memcpy(x, d->x, sizeof(x));
    if (arm_rk4(&d->arm, x, u, ARM_INTERNAL_STEP, (long)n)) return -1;
    for (j = 0; j < ARM_NX; j++)
        if (!isfinite(x[j])) return -1;
    memcpy(d->x, x, sizeof(x));
    return 0;
}

/* PlantNode.reset: back to x0, setpoints cleared; the next SYNC samples without stepping. */
static int bench_reset(Device *d) {
    int i;
    if (fmu_reset(d)) return -1;
    memcpy(d->x_reset, d->x, sizeof(d->x));
    for (i = 0; i < N_DRIVES; i++) {
        Drive *r = &d->drives[i];
        r->latched = r->pending = r->applied = 0;
        r->fresh = 0;
        r->consecutive_missed = 0;
    }
    d->fresh = 1;
    d->k = 0;
    memset(d->tau, 0, sizeof(d->tau));
    return 0;
}

/* ---- heartbeat producer (canopen NmtSlave + a cyclic task that sends at once) -------- */

static void hb_send(Device *d, Node *n) {
    uint8_t b = (uint8_t)n->nmt_raw;
    put(d, CO_HEARTBEAT_BASE + (uint32_t)n->id, &b, 1);
}

static void start_heartbeat(Device *d, Node *n, uint32_t ms) {
    n->hb_on = 0;
    if (ms == 0) return;
    n->hb_on = 1;
    n->hb_start = d->now;
    n->hb_period = ms / 1000.0;
    n->hb_n = 1;
    hb_send(d, n);
}

static double hb_due(const Node *n) {
    return n->hb_on ? n->hb_start + (double)n->hb_n * n->hb_period : INFINITY;
}

/* ---- object dictionary access (canopen LocalNode.get_data / set_data) ---------------- */

typedef struct { uint8_t b[64]; size_t len; uint32_t abort; } Value;

static int od_find(const Node *n, uint16_t index, uint8_t sub) {
    int i;
    for (i = 0; i < n->n_od; i++)
        if (n->od[i].index == index && n->od[i].sub == sub) return i;
    return -1;
}

static uint32_t od_exists(const Node *n, uint16_t index, uint8_t sub) {
    int i, any = 0;
    for (i = 0; i < n->n_od; i++) {
        if (n->od[i].index != index) continue;
        any = 1;
        if (n->od[i].sub == sub) return 0;
    }
    return any ? OD_ABORT_NO_SUBINDEX : OD_ABORT_NO_OBJECT;
}

static int is_signed(int type) {
    return type == OD_T_INTEGER8 || type == OD_T_INTEGER16 || type == OD_T_INTEGER32;
}

/* struct.pack of an integer into the entry's type; a value out of range is canopen's
 * ValueError, answered with the general abort. */
static void enc_int(const OdEntry *e, int64_t v, Value *out) {
    int bits = 8 * e->size, j;
    if (e->type == OD_T_REAL64) {
        double x = (double)v;
        memcpy(out->b, &x, 8);
        out->len = 8;
        return;
    }
    if (is_signed(e->type) ? (v < -(INT64_C(1) << (bits - 1)) || v >= (INT64_C(1) << (bits - 1)))
                           : (v < 0 || v >= (INT64_C(1) << bits))) {
        out->abort = SDO_ABORT_GENERAL;
        return;
    }
    for (j = 0; j < e->size; j++) out->b[j] = (uint8_t)((uint64_t)v >> (8 * j));
    out->len = e->size;
}

static void enc_real(const OdEntry *e, double v, Value *out) {
    if (e->type != OD_T_REAL64) {
        enc_int(e, (int64_t)v, out);
        return;
    }
    memcpy(out->b, &v, 8);
    out->len = 8;
}

static int64_t dec_int(const OdEntry *e, const uint8_t *b) {
    uint64_t v = 0;
    int j;
    for (j = 0; j < e->size; j++) v |= (uint64_t)b[j] << (8 * j);
    if (is_signed(e->type) && e->size < 8 && (v >> (8 * e->size - 1)) & 1)
        v |= ~UINT64_C(0) << (8 * e->size);
    return (int64_t)v;
}

static int drive_index(int id) { return id >= 1 && id <= 3 ? id - 1 : -1; }

static int pdo_object(uint16_t index) {
    return index == OD_RPDO1_COMMUNICATION || index == OD_RPDO1_MAPPING ||
           index == OD_TPDO1_COMMUNICATION || index == OD_TPDO1_MAPPING;
}

/* The read callback of plant_services: 1 if the value is live (in *out), else 0. */
static int live_read(Device *d, const Node *n, const OdEntry *e, Value *out) {
    uint16_t index = e->index;
    uint8_t sub = e->sub;
    if (n->kind == KIND_DRIVE) {
        int i = drive_index(n->id);
        const Drive *r = &d->drives[i];
        if (pdo_object(index)) {
            const Pdo *p = index < OD_TPDO1_COMMUNICATION ? &r->rpdo : &r->tpdo;
            int64_t v;
            if (index == OD_RPDO1_COMMUNICATION || index == OD_TPDO1_COMMUNICATION)
                v = sub == 0 ? 2 : sub == 1 ? (int64_t)(p->flags | (p->base + (uint32_t)n->id)) : p->type;
            else
                v = sub == 0 ? (int64_t)p->count : (int64_t)p->entries[sub - 1];
            enc_int(e, v, out);
            return 1;
        }
        switch (index) {
        case OD_ERROR_HISTORY:
            if (sub == 0) enc_int(e, r->n_history, out);
            else if (sub > r->n_history) out->abort = OD_ABORT_NO_DATA;
            else enc_int(e, r->history[sub - 1], out);
            return 1;
        case OD_POSITION_ACTUAL:   /* counts as the AS5045 rounds them, multi-turn */
        case OD_VELOCITY_ACTUAL: {
            double c = floor(d->x[(index == OD_POSITION_ACTUAL ? 0 : 3) + i] / COUNT + 0.5);
            if (!(c > -9.2e18 && c < 9.2e18)) out->abort = SDO_ABORT_GENERAL;
            else enc_int(e, (int64_t)c, out);
            return 1;
        }
        case OD_STATUSWORD: enc_int(e, statusword(r), out); return 1;
        case OD_MODES_OF_OPERATION_DISPLAY:
        case OD_MODES_OF_OPERATION: enc_int(e, r->mode, out); return 1;
        case OD_TORQUE_ACTUAL: enc_int(e, r->applied, out); return 1;
        case OD_ERROR_CODE: enc_int(e, r->fault_code, out); return 1;
        case OD_ERROR_REGISTER:
            enc_int(e, r->state == CIA402_FAULT ? error_register(r->fault_code) : 0, out);
            return 1;
        case OD_MAX_TORQUE: enc_int(e, r->max_torque, out); return 1;
        case OD_TARGET_TORQUE: enc_int(e, r->latched, out); return 1;
        case OD_COMMUNICATION_CYCLE: enc_int(e, r->cycle_us, out); return 1;
        case OD_CONSUMER_HEARTBEAT:
            enc_int(e, sub == 1 ? ((int64_t)r->hb_node << 16 | r->hb_ms) : 1, out);
            return 1;
        default: return 0;
        }
    }
    if (n->kind == KIND_BENCH) {
        uint32_t missed = 0;
        int j;
        switch (index) {
        case OD_BENCH_X0:
            for (j = 0; j < ARM_NX; j++) memcpy(out->b + 8 * j, &d->x0[j], 8);
            out->len = 48;
            return 1;
        case OD_BENCH_TRUTH_STREAM: enc_int(e, d->truth_stream, out); return 1;
        case OD_BENCH_SETPOINT_TIMING: enc_int(e, d->delayed, out); return 1;
        case OD_BENCH_FMU_TIME: enc_real(e, device_plant_time(d), out); return 1;
        case OD_BENCH_STEPS: enc_int(e, d->k, out); return 1;
        case OD_BENCH_MISSED_SETPOINTS:
            for (j = 0; j < N_DRIVES; j++) missed += d->drives[j].missed;
            enc_int(e, missed, out);
            return 1;
        case OD_BENCH_PERIOD: enc_real(e, d->cfg.period, out); return 1;
        case OD_BENCH_SETPOINTS_RECEIVED: enc_int(e, d->stat_rpdo, out); return 1;
        case OD_BENCH_BAD_FRAMES: enc_int(e, d->stat_bad, out); return 1;
        case OD_BENCH_RESET_AVAILABLE: enc_int(e, d->cfg.can_reset != 0, out); return 1;
        default: return 0;
        }
    }
    if (index == OD_ENCODER_WORD || index == OD_ENCODER_COUNTER) {
        const uint8_t *f = d->enc[n->id - 0x11];
        int64_t v = !d->have_enc ? 0 : index == OD_ENCODER_WORD ? (int64_t)(rd32(f) & 0xFFFFFF) : f[3];
        enc_int(e, v, out);
        return 1;
    }
    return 0;
}

static void get_data(Device *d, const Node *n, int k, Value *out) {
    const OdEntry *e = &n->od[k];
    out->len = 0;
    out->abort = 0;
    if (live_read(d, n, e, out)) return;
    if (n->stored_len[k] >= 0) {
        out->len = (size_t)n->stored_len[k];
        memcpy(out->b, n->stored[k], out->len);
        return;
    }
    if (e->index == OD_PRODUCER_HEARTBEAT) {   /* od.build: the node's heartbeat_ms */
        enc_int(e, d->cfg.heartbeat_ms, out);
        return;
    }
    if (!e->has_default) {
        out->abort = SDO_ABORT_RESOURCE;
        return;
    }
    if (e->type == OD_T_VISIBLE_STRING) {
        size_t len = strlen(e->str);
        if (len > sizeof(out->b)) len = sizeof(out->b);
        memcpy(out->b, e->str, len);
        out->len = len;
    } else if (e->type == OD_T_REAL64) {
        enc_real(e, e->rval, out);
    } else {
        enc_int(e, e->ival + (e->node_relative ? n->id : 0), out);
    }
}

static uint32_t pdo_write(const Node *n, Pdo *p, uint16_t index, uint8_t sub, int64_t v) {
    const uint32_t layout[2] = {p->tx ? OD_TPDO1_LAYOUT_0 : OD_RPDO1_LAYOUT_0,
                                p->tx ? OD_TPDO1_LAYOUT_1 : OD_RPDO1_LAYOUT_1};
    if (index == OD_RPDO1_COMMUNICATION || index == OD_TPDO1_COMMUNICATION) {
        if (sub == 1) {
            int valid;
            if ((v & 0x3FFFFFFF) != (int64_t)(p->base + (uint32_t)n->id)) return OD_ABORT_VALUE_RANGE;
            if (p->tx && !(v & OD_PDO_NO_RTR)) return OD_ABORT_VALUE_RANGE;
            valid = !(v & OD_PDO_INVALID);
            if (valid && p->count != 2) return OD_ABORT_INCOMPATIBLE;
            p->flags = (uint32_t)v & 0xC0000000u;
            p->valid = valid;
        } else if ((p->tx && v != OD_SYNC_EVERY) || (!p->tx && v > 240)) {
            return OD_ABORT_VALUE_RANGE;
        } else {
            p->type = (int)v;
        }
        return 0;
    }
    if (p->valid || (sub > 0 && p->count != 0)) return OD_ABORT_UNSUPPORTED;
    if (sub == 0) {
        if (v > 2) return OD_ABORT_MAP_LENGTH;
        if (v && v < 2) return OD_ABORT_INCOMPATIBLE;
        if (v && (p->entries[0] != layout[0] || p->entries[1] != layout[1])) return OD_ABORT_NOT_MAPPABLE;
        p->count = (int)v;
        return 0;
    }
    if (v) {
        uint32_t code = od_exists(n, (uint16_t)(v >> 16), (uint8_t)(v >> 8));
        if (code) return code;
        if ((uint32_t)v != layout[sub - 1]) return OD_ABORT_NOT_MAPPABLE;
    }
    p->entries[sub - 1] = (uint32_t)v;
    return 0;
}

/* The write callback of plant_services; 0 or an abort code. */
static uint32_t live_write(Device *d, Node *n, const OdEntry *e, const uint8_t *data, size_t len) {
    uint16_t index = e->index;
    if (e->n_accepts) {
        int64_t v = dec_int(e, data);
        int j, ok = 0;
        for (j = 0; j < e->n_accepts; j++) ok |= v == e->accepts[j];
        if (!ok) return OD_ABORT_VALUE_RANGE;
    }
    if (index == OD_PRODUCER_HEARTBEAT) return 0;
    if (n->kind == KIND_DRIVE) {
        int i = drive_index(n->id);
        Drive *r = &d->drives[i];
        if (pdo_object(index)) {
            int tx = index >= OD_TPDO1_COMMUNICATION;
            if (n->nmt_raw == CO_NMT_OPERATIONAL) return OD_ABORT_DEVICE_STATE;
            return pdo_write(n, tx ? &r->tpdo : &r->rpdo, index, e->sub, dec_int(e, data));
        }
        switch (index) {
        case OD_ERROR_HISTORY:
            if (data[0] != 0) return OD_ABORT_VALUE_RANGE;
            r->n_history = 0;
            break;
        case OD_CONTROLWORD: controlword(d, i, (int)rd16(data)); break;
        case OD_MODES_OF_OPERATION: r->mode = (int8_t)data[0]; break;
        case OD_TARGET_TORQUE: r->latched = (int16_t)rd16(data); break;
        case OD_MAX_TORQUE: r->max_torque = (int)rd16(data); break;
        case OD_COMMUNICATION_CYCLE:
            r->cycle_us = rd32(data);
            arm_watchdogs(d);
            break;
        case OD_CONSUMER_HEARTBEAT:
            if (e->sub == 1) {
                uint32_t v = rd32(data);
                r->hb_node = (int)((v >> 16) & 0x7F);
                r->hb_ms = (int)(v & 0xFFFF);
                arm_watchdogs(d);
            }
            break;
        default: break;    /* 0x1005, 0x6007, 0x605A: only stored */
        }
    } else if (n->kind == KIND_BENCH) {
        int j;
        switch (index) {
        case OD_BENCH_COMMAND:
            if (data[0] == OD_BENCH_RESET) {
                if (!d->cfg.can_reset) return OD_ABORT_DEVICE_STATE;   /* a robot */
                if (bench_reset(d)) return SDO_ABORT_GENERAL;
            } else if (data[0] != OD_BENCH_MARK && data[0] != 0) {
                return OD_ABORT_VALUE_RANGE;
            }
            break;
        case OD_BENCH_X0: {
            double x0[ARM_NX];
            if (len != 48) return OD_ABORT_LENGTH;
            for (j = 0; j < ARM_NX; j++) {
                memcpy(&x0[j], data + 8 * j, 8);
                if (!isfinite(x0[j])) return OD_ABORT_VALUE_RANGE;
            }
            memcpy(d->x0, x0, sizeof(x0));
            break;
        }
        case OD_BENCH_TRUTH_STREAM: d->truth_stream = data[0] != 0; break;
        case OD_BENCH_SETPOINT_TIMING:
            if (data[0] >= 2) return OD_ABORT_VALUE_RANGE;
            d->delayed = data[0];
            break;
        default: break;
        }
    }
    if (d->n_emcy) flush_emcy(d);   /* e.g. EMCY 0x0000 of a fault reset, before the answer */
    return 0;
}

static uint32_t set_data(Device *d, Node *n, int k, const uint8_t *data, size_t len) {
    const OdEntry *e = &n->od[k];
    uint32_t code;
    if (e->access != OD_ACCESS_RW) return OD_ABORT_READ_ONLY;
    if (e->size && len != e->size) return OD_ABORT_LENGTH;
    if (e->index == OD_PRODUCER_HEARTBEAT) start_heartbeat(d, n, rd16(data));   /* NmtSlave.on_write */
    code = live_write(d, n, e, data, len);
    if (code) return code;
    if (len <= STORE_MAX) {
        memcpy(n->stored[k], data, len);
        n->stored_len[k] = (int8_t)len;
    }
    return 0;
}

/* ---- SDO server (plant_services._sdo_guard around canopen's SdoServer) --------------- */

static void sdo_send(Device *d, const Node *n, const uint8_t b[8]) {
    put(d, CO_SDO_TX_BASE + (uint32_t)n->id, b, 8);
}

static void sdo_abort(Device *d, const Node *n, uint16_t index, uint8_t sub, uint32_t code) {
    uint8_t b[8];
    b[0] = 0x80;
    le16(b + 1, index);
    b[3] = sub;
    le32(b + 4, code);
    sdo_send(d, n, b);
}

static void sdo_request(Device *d, Node *n, const uint8_t *data) {
    int ccs = data[0] >> 5, cmd = data[0], k;
    uint16_t index = (uint16_t)rd16(data + 1);
    uint8_t sub = data[3], b[8];
    uint32_t code;
    Value v;

    if (n->nmt_raw == CO_NMT_STOPPED) return;         /* CiA 301: no SDO in Stopped */
    if (ccs == 1 || ccs == 2) {
        code = od_exists(n, index, sub);
        k = od_find(n, index, sub);
        if (!code && ccs == 1 && n->od[k].access != OD_ACCESS_RW) code = OD_ABORT_READ_ONLY;
        if (code) {
            sdo_abort(d, n, index, sub, code);
            return;
        }
    } else if ((ccs != 0 && ccs != 3 && ccs != 4) || (ccs != 4 && !n->sdo_started)) {
        int keep = ccs == 5 || ccs == 6;
        sdo_abort(d, n, keep ? index : 0, keep ? sub : 0, OD_ABORT_COMMAND);
        return;
    }
    memset(b, 0, sizeof(b));
    switch (ccs) {
    case 2:     /* initiate upload */
        n->sdo_started = 1;
        n->sdo_index = index;
        n->sdo_sub = sub;
        get_data(d, n, od_find(n, index, sub), &v);
        if (v.abort) {
            sdo_abort(d, n, index, sub, v.abort);
            return;
        }
        if (v.len == 0) {
            sdo_abort(d, n, index, sub, OD_ABORT_NO_DATA);
            return;
        }
        b[0] = 0x40 | 0x01;
        if (v.len <= 4) {
            b[0] |= 0x02 | (uint8_t)((4 - v.len) << 2);
            memcpy(b + 4, v.b, v.len);
        } else {
            le32(b + 4, (uint32_t)v.len);
            memcpy(n->buf, v.b, v.len);
            n->buf_len = v.len;
            n->buf_pos = 0;
            n->buf_none = 0;
            n->toggle = 0;
        }
        le16(b + 1, index);
        b[3] = sub;
        sdo_send(d, n, b);
        return;
    case 3: {   /* upload segment */
        size_t size;
        if ((cmd & SDO_TOGGLE) != n->toggle) {
            sdo_abort(d, n, n->sdo_index, n->sdo_sub, OD_ABORT_TOGGLE);
            return;
        }
        if (n->buf_none) {      /* canopen: TypeError on None, the general abort */
            sdo_abort(d, n, n->sdo_index, n->sdo_sub, SDO_ABORT_GENERAL);
            return;
        }
        size = n->buf_len - n->buf_pos;
        if (size > 7) size = 7;
        memcpy(b + 1, n->buf + n->buf_pos, size);
        n->buf_pos += size;
        b[0] = (uint8_t)(n->toggle | (int)((7 - size) << 1) | (n->buf_pos == n->buf_len ? 1 : 0));
        n->toggle ^= SDO_TOGGLE;
        sdo_send(d, n, b);
        return;
    }
    case 1:     /* initiate download */
        n->sdo_started = 1;
        n->sdo_index = index;
        n->sdo_sub = sub;
        if (cmd & 0x02) {
            size_t size = (cmd & 0x01) ? (size_t)(4 - ((cmd >> 2) & 0x3)) : 4;
            code = set_data(d, n, od_find(n, index, sub), data + 4, size);
            if (code) {
                sdo_abort(d, n, index, sub, code);
                return;
            }
        } else {
            n->buf_none = 0;
            n->buf_len = n->buf_pos = 0;
            n->toggle = 0;
        }
        b[0] = 0x60;
        le16(b + 1, index);
        b[3] = sub;
        sdo_send(d, n, b);
        return;
    case 0: {   /* download segment */
        int last = 8 - ((cmd >> 1) & 0x7);
        if ((cmd & SDO_TOGGLE) != n->toggle) {
            sdo_abort(d, n, n->sdo_index, n->sdo_sub, OD_ABORT_TOGGLE);
            return;
        }
        if (n->buf_none) {
            sdo_abort(d, n, n->sdo_index, n->sdo_sub, SDO_ABORT_GENERAL);
            return;
        }
        /* the buffer holds what is left of an upload, as canopen's does */
        if (n->buf_pos) {
            memmove(n->buf, n->buf + n->buf_pos, n->buf_len - n->buf_pos);
            n->buf_len -= n->buf_pos;
            n->buf_pos = 0;
        }
        if (last > 1) {
            if (n->buf_len + (size_t)(last - 1) > SDO_BUF_MAX) {
                sdo_abort(d, n, n->sdo_index, n->sdo_sub, SDO_ABORT_GENERAL);
                return;
            }
            memcpy(n->buf + n->buf_len, data + 1, (size_t)(last - 1));
            n->buf_len += (size_t)(last - 1);
        }
        if (cmd & 0x01) {
            k = od_find(n, n->sdo_index, n->sdo_sub);
            code = k < 0 ? OD_ABORT_NO_OBJECT : set_data(d, n, k, n->buf, n->buf_len);
            if (code) {
                sdo_abort(d, n, n->sdo_index, n->sdo_sub, code);
                return;
            }
        }
        b[0] = (uint8_t)(0x20 | n->toggle);
        n->toggle ^= SDO_TOGGLE;
        sdo_send(d, n, b);
        return;
    }
    default:    /* 4: the client aborts; nothing to answer */
        return;
    }
}

/* ---- NMT (canopen NmtSlave.on_command, then PlantServices._on_nmt) ------------------- */

static int command_to_state(int cmd) {
    switch (cmd) {
    case 1: return 5;
    case 2: return 4;
    case 80: return 80;
    case 96: return 96;
    case 128: return 127;
    case 129: case 130: return 0;
    default: return -1;
    }
}

static void on_nmt(Device *d, const uint8_t *data, int len) {
    int cmd, target, i, s;
    if (len < 2) return;    /* canopen fails to unpack it: nothing happens */
    cmd = data[0];
    target = data[1];
    s = command_to_state(cmd);
    for (i = 0; i < N_NODES; i++)
        if ((target == 0 || target == d->nodes[i].id) && s >= 0) d->nodes[i].nmt_raw = s;
    if (len != 2) return;
    for (i = 0; i < N_NODES; i++) {
        Node *n = &d->nodes[i];
        int di = drive_index(n->id);
        if (target != 0 && target != n->id) continue;
        if (cmd == CO_NMT_RESET_NODE || cmd == CO_NMT_RESET_COMMUNICATION) {
            Value v;
            uint8_t zero = 0;
            if (di >= 0) {
                Drive *r = &d->drives[di];
                if (cmd == CO_NMT_RESET_NODE) {
                    sm_boot(r);
                    drive_clear(r);
                }
                boot_communication(r);   /* CiA 301: both resets restore 0x1000-0x1FFF */
                arm_watchdogs(d);
            }
            n->nmt_raw = 0;
            put(d, CO_HEARTBEAT_BASE + (uint32_t)n->id, &zero, 1);   /* boot-up */
            n->nmt_raw = CO_NMT_PREOP;
            get_data(d, n, od_find(n, OD_PRODUCER_HEARTBEAT, 0), &v);
            start_heartbeat(d, n, v.abort ? 0 : rd16(v.b));
        }
        n->nmt = n->nmt_raw;
        if (di >= 0 && n->nmt != CO_NMT_OPERATIONAL) {
            /* PDOs stop: a drive that can no longer hear RPDOs disables */
            if (d->drives[di].state == CIA402_OPERATION_ENABLED) controlword(d, di, 0x0000);
            d->drives[di].latched = d->drives[di].pending = 0;
        }
    }
}

/* ---- hot path (PlantNode._on_sync, _on_rpdo, _watchdog) ------------------------------ */

static void take_rpdos(Device *d) {
    int i;
    for (i = 0; i < N_DRIVES; i++) {
        Drive *r = &d->drives[i];
        if (!r->has_rx) continue;
        r->has_rx = 0;
        if (!sm_holds(r, r->rx_cw)) controlword(d, i, r->rx_cw);
        if (r->state == CIA402_OPERATION_ENABLED) {
            r->latched = r->rx_target;
            r->fresh = 1;
            r->armed = 1;
        }
    }
}

static int angle_to_counts(double q, double offset) {
    double c = fmod(floor((q + offset) / COUNT + 0.5), CO_COUNTS_PER_REV);
    if (c < 0) c += CO_COUNTS_PER_REV;
    return (int)c;
}

/* status: the word's status bits (CO_OCF ...); bad_parity: the parity bit inverted */
static void encoder_frame(int angle, uint32_t status, int bad_parity, int counter, uint8_t out[4]) {
    uint32_t w17 = (uint32_t)angle << 5 | (status & 0x3Eu) >> 1, par = 0, v;
    for (v = w17; v; v >>= 1) par ^= v & 1;    /* even parity over the 17 bits */
    le32(out, ((w17 << 1) | (par ^ (bad_parity ? 1u : 0u))) | (uint32_t)counter << 24);
}

static void on_sync(Device *d, int counter) {
    static const uint32_t truth_id[3] = {CO_TPDO1_BASE + CO_BENCH_NODE, CO_TPDO2_BASE + CO_BENCH_NODE,
                                         CO_TPDO3_BASE + CO_BENCH_NODE};
    double tau[ARM_NU] = {0.0, 0.0, 0.0};
    uint8_t slot[9][8];
    int have[9] = {0}, len[9] = {0}, i, j;
    uint32_t id[9];

    take_rpdos(d);
    d->injected = 0;
    d->sync_armed = any_enabled(d);
    d->last_sync = d->now;
    for (i = 0; i < N_DRIVES; i++) {
        Drive *r = &d->drives[i];
        int cmd, m;
        if (r->state == CIA402_QUICK_STOP_ACTIVE) r->state = CIA402_SWITCH_ON_DISABLED;   /* 12 */
        if (r->state == CIA402_OPERATION_ENABLED && r->armed) {
            if (r->fresh) {
                r->consecutive_missed = 0;
            } else {
                r->missed++;
                r->consecutive_missed++;
                if (r->consecutive_missed >= d->cfg.rpdo_timeout)
                    fault(d, i, CO_EMCY_RPDO_TIMEOUT, "RPDO timeout");
            }
        }
        r->fresh = 0;
        cmd = r->latched;
        if (d->delayed) {
            int t = r->pending;
            r->pending = cmd;
            cmd = t;
        }
        m = r->max_torque;
        r->internal_limit = cmd > m || cmd < -m;
        cmd = cmd > m ? m : (cmd < -m ? -m : cmd);
        if (!torque_enabled(r)) cmd = 0;
        r->applied = r->commanded = cmd;
        if (d->inj.fault_code[i] && r->state != CIA402_FAULT) {   /* kinds.Emcy, FaultBit */
            fault_(d, i, (uint16_t)d->inj.fault_code[i], "injected", !d->inj.fault_silent[i]);
            d->injected |= 1 << i;
            cmd = 0;
        } else if (d->inj.rogue_on[i]) {                           /* kinds.Rogue */
            cmd = d->inj.rogue[i];
            r->applied = cmd;
        }
        tau[i] = cmd * (CO_RATED_TORQUE_MNM * 1e-6);   /* codec.TORQUE_UNIT */
    }
    if (d->fresh) {
        d->fresh = 0;
        memset(tau, 0, sizeof(tau));
        for (i = 0; i < N_DRIVES; i++) d->drives[i].applied = 0;
    } else {
        if (fmu_step(d, tau)) {   /* the FMU refuses: the Python hot loop dies */
            for (i = 0; i < N_DRIVES; i++) fault(d, i, CO_EMCY_INJECTED, "plant error");
            flush_emcy(d);
            d->dead = 1;
            return;
        }
        d->k++;
    }
    memcpy(d->tau, tau, sizeof(tau));

    for (i = 0; i < 3; i++) {   /* kinds.Status, Parity */
        uint32_t m = (uint32_t)d->inj.status_mask[i];
        encoder_frame(angle_to_counts(d->x[i], d->cfg.encoder_offsets[i]),
                      (CO_OCF & ~m) | ((uint32_t)d->inj.status[i] & m), d->inj.parity[i], counter, d->enc[i]);
    }
    d->have_enc = 1;
    for (i = 0; i < 3; i++) {
        if (d->nodes[3 + i].nmt == CO_NMT_OPERATIONAL) {
            have[i] = 1;
            id[i] = CO_TPDO1_BASE + (uint32_t)d->nodes[3 + i].id;
            memcpy(slot[i], d->enc[i], 4);
            len[i] = 4;
        }
    }
    if (d->truth_stream && d->nodes[6].nmt == CO_NMT_OPERATIONAL) {
        for (i = 0; i < 3; i++) {
            float q = (float)d->x[i], qd = (float)d->x[3 + i];
            have[3 + i] = 1;
            id[3 + i] = truth_id[i];
            memcpy(slot[3 + i], &q, 4);
            memcpy(slot[3 + i] + 4, &qd, 4);
            len[3 + i] = 8;
        }
    }
    for (i = 0; i < N_DRIVES; i++) {
        const Drive *r = &d->drives[i];
        if (d->nodes[i].nmt == CO_NMT_OPERATIONAL && r->tpdo.valid) {
            have[6 + i] = 1;
            id[6 + i] = CO_TPDO1_BASE + (uint32_t)NODE_ID[i];
            le16(slot[6 + i], statusword(r));
            le16(slot[6 + i] + 2, (uint16_t)(int16_t)r->applied);
            len[6 + i] = 4;
        }
    }
    arm_watchdogs(d);
    for (j = 0; j < 9; j++) {
        int s = ORDERS[d->cfg.answer_order][j];
        if (have[s]) put(d, id[s], slot[s], len[s]);
    }
    if (d->n_emcy) flush_emcy(d);
}

static void watchdog(Device *d) {
    int i;
    for (i = 0; i < N_DRIVES; i++) {
        Drive *r = &d->drives[i];
        if (r->state != CIA402_OPERATION_ENABLED) continue;
        if (d->sync_armed && d->now >= d->last_sync + sync_limit(d, r))
            fault(d, i, CO_EMCY_SYNC_TIMEOUT, "SYNC timeout");
        else if (r->hb_ms > 0 && r->hb_node == CO_MASTER_NODE && d->have_hb &&
                 d->now >= d->last_hb + r->hb_ms * 1e-3)
            fault(d, i, CO_EMCY_HEARTBEAT, "master heartbeat lost");
    }
    if (!any_enabled(d)) d->sync_armed = 0;
    arm_watchdogs(d);
    flush_emcy(d);
}

/* ---- the API ------------------------------------------------------------------------- */

Device *device_new(const DeviceConfig *cfg, const ArmConst *arm) {
    Device *d;
    double n;
    int j;
    if (!cfg || !arm) return NULL;
    /* what PlantNode and ArmFMU refuse */
    n = cfg->period > 0 ? (double)llround(cfg->period / ARM_INTERNAL_STEP) : 0.0;
    if (!(cfg->period > 0) || !isfinite(cfg->period) || n < 1 ||
        fabs(n * ARM_INTERNAL_STEP - cfg->period) > 1e-9 * cfg->period)
        return NULL;
    if (!(cfg->sync_timeout > 0) || !isfinite(cfg->sync_timeout) || cfg->sync_loss_cycles < 1 ||
        cfg->rpdo_timeout < 1 || cfg->heartbeat_ms <= 0 || cfg->heartbeat_ms > 0xFFFF ||
        cfg->answer_order < 0 || cfg->answer_order > 2 || cfg->max_torque < 0 || cfg->max_torque > 0xFFFF)
        return NULL;
    for (j = 0; j < ARM_NX; j++)
        if (!isfinite(cfg->x0[j])) return NULL;
    d = calloc(1, sizeof(*d));
    if (!d) return NULL;
    d->cfg = *cfg;
    d->arm = d->arm_next = *arm;
    device_power_on(d, 0.0);
    d->q_len = 0;     /* device_new sends nothing; device_power_on does */
    d->q_head = 0;
    return d;
}

void device_free(Device *d) {
    if (!d) return;
    free(d->q);
    free(d);
}

void device_power_on(Device *d, double t) {
    int i;
    d->now = t;
    for (i = 0; i < N_DRIVES; i++) {
        Drive *r = &d->drives[i];
        memset(r, 0, sizeof(*r));
        sm_boot(r);
        r->max_torque = d->cfg.max_torque;
        drive_clear(r);
        boot_communication(r);
    }
    for (i = 0; i < N_NODES; i++) {
        Node *n = &d->nodes[i];
        memset(n, 0, sizeof(*n));
        n->id = NODE_ID[i];
        n->kind = i < 3 ? KIND_DRIVE : i < 6 ? KIND_ENCODER : KIND_BENCH;
        n->od = n->kind == KIND_DRIVE ? od_drive : n->kind == KIND_ENCODER ? od_encoder : od_bench;
        n->n_od = n->kind == KIND_DRIVE ? OD_DRIVE_N : n->kind == KIND_ENCODER ? OD_ENCODER_N : OD_BENCH_N;
        memset(n->stored_len, -1, sizeof(n->stored_len));
        n->buf_none = 1;
        n->nmt = CO_NMT_PREOP;
    }
    memcpy(d->x0, d->cfg.x0, sizeof(d->x0));
    d->arm = d->arm_next;
    d->truth_stream = d->cfg.truth_stream != 0;
    d->delayed = d->cfg.delayed != 0;
    d->fresh = 1;
    d->k = 0;
    d->counter = 0;
    memset(d->tau, 0, sizeof(d->tau));
    d->sync_armed = d->have_hb = 0;
    d->last_sync = d->last_hb = 0.0;
    d->wd_at = INFINITY;
    d->have_enc = 0;
    d->stat_rpdo = d->stat_bad = 0;
    d->n_emcy = 0;
    d->dead = 0;
    fmu_reset(d);
    memcpy(d->x_reset, d->x, sizeof(d->x));
    /* boot-up, then pre-operational with the heartbeat running, node by node */
    for (i = 0; i < N_NODES; i++) {
        Node *n = &d->nodes[i];
        uint8_t zero = 0;
        put(d, CO_HEARTBEAT_BASE + (uint32_t)n->id, &zero, 1);
        n->nmt_raw = CO_NMT_PREOP;
        start_heartbeat(d, n, (uint32_t)d->cfg.heartbeat_ms);
    }
}

void device_advance(Device *d, double t) {
    int guard = 0;
    for (;;) {
        Node *first = NULL;
        double due = INFINITY, wd = d->dead ? INFINITY : d->wd_at;
        int i;
        for (i = 0; i < N_NODES; i++) {
            double v = hb_due(&d->nodes[i]);
            if (v < due) { due = v; first = &d->nodes[i]; }
        }
        if (due > t && wd > t) break;
        if (++guard > 1000000) break;   /* a clock that cannot advance: give up, never hang */
        if (due <= wd) {    /* heartbeats first at a tie */
            if (due > d->now) d->now = due;
            hb_send(d, first);
            first->hb_n++;
        } else {
            if (wd > d->now) d->now = wd;
            watchdog(d);
        }
    }
    if (t > d->now) d->now = t;
}

void device_receive(Device *d, double t, const DeviceFrame *f) {
    uint32_t id = f->id;
    int len = f->len > 8 ? 8 : f->len, i;
    device_advance(d, t);
    if (id == CO_NMT_ID) {
        on_nmt(d, f->data, len);
        return;
    }
    for (i = 0; i < N_NODES; i++) {
        if (id == CO_SDO_RX_BASE + (uint32_t)d->nodes[i].id) {
            if (len == 8) sdo_request(d, &d->nodes[i], f->data);
            return;
        }
    }
    if (d->dead) return;
    if (id == CO_SYNC_ID) {
        if (len == 1) d->counter = f->data[0];
        else if (len == 0) d->counter = d->counter % CO_SYNC_COUNTER_MAX + 1;
        else { d->stat_bad++; return; }
        on_sync(d, d->counter);
    } else if (id >= CO_RPDO1_BASE + 1 && id <= CO_RPDO1_BASE + 3) {
        Drive *r = &d->drives[id - CO_RPDO1_BASE - 1];
        if (len != 4) { d->stat_bad++; return; }
        if (d->nodes[id - CO_RPDO1_BASE - 1].nmt != CO_NMT_OPERATIONAL || !r->rpdo.valid) return;
        r->has_rx = 1;
        r->rx_cw = (int)rd16(f->data);
        r->rx_target = (int16_t)rd16(f->data + 2);
        r->rpdo_rx++;
        d->stat_rpdo++;
    } else if (id == CO_MASTER_HEARTBEAT_ID) {
        d->have_hb = 1;
        d->last_hb = d->now;
        arm_watchdogs(d);
    }
    /* other identifiers: not consumed (the Python stand-in's bus filters drop them) */
}

int device_take(Device *d, DeviceFrame *f) {
    if (!d->q_len) return 0;
    *f = d->q[d->q_head++];
    if (--d->q_len == 0) d->q_head = 0;
    return 1;
}

double device_next_event(const Device *d) {
    double t = d->dead ? INFINITY : d->wd_at;
    int i;
    for (i = 0; i < N_NODES; i++) {
        double v = hb_due(&d->nodes[i]);
        if (v < t) t = v;
    }
    return t;
}

void device_truth(const Device *d, double x[ARM_NX], double tau[ARM_NU]) {
    memcpy(x, d->x, sizeof(d->x));
    memcpy(tau, d->tau, sizeof(d->tau));
}

void device_set_arm(Device *d, const ArmConst *arm) { d->arm_next = *arm; }

void device_fault(Device *d, int drive, uint16_t code) {
    if (drive < 1 || drive > N_DRIVES) return;
    fault(d, drive - 1, code, "injected");
    flush_emcy(d);
}

void device_set_faults(Device *d, const DeviceFaults *f) { d->inj = *f; }

int device_drive_error(const Device *d, int i) {
    return d->drives[i].state == CIA402_FAULT ? d->drives[i].fault_code : 0;
}

int device_drive_commanded(const Device *d, int i) { return d->drives[i].commanded; }

int device_injected(const Device *d) { return d->injected; }

double device_plant_time(const Device *d) { return 0.0 + (double)d->k * d->cfg.period; }

int device_failed(const Device *d) { return d->dead; }

void device_sync_state(const Device *d, int32_t *k, int32_t *counter) {
    *k = (int32_t)d->k;
    *counter = (int32_t)d->counter;
}
