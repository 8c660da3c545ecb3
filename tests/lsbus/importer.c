/* A minimal FMI-LS-BUS 1.0 CAN importer, written from the standard's text (FMI-LS-BUS 1.0,
 * "Network Abstraction" and "CAN, CAN FD, CAN XL") and the FMI 3.0 C API alone. It shares no
 * code with the FMU or with hil-oc's Python: it is the bus, and the test is the controller.
 *
 *   importer LIB TOKEN RESOURCES RX_DATA RX_CLOCK TX_DATA TX_CLOCK TX_MODE < script
 *
 * LIB: the FMU's binaries/<platform>/<id>.so; TOKEN: its instantiationToken; RESOURCES: the
 * unzipped resources/ folder; the four value references of the Bus Terminal's members;
 * TX_MODE: "triggered" (Tx_Clock an output Clock: fmi3GetClock) or "timed" (a time-based
 * input Clock: fmi3GetIntervalDecimal, then fmi3SetClock when it is due; written to the
 * standard but not exercised by a test: arm_bus.fmu's Tx_Clock is triggered).
 *
 * Script, one command a line ('#' starts a comment):
 *   bool VR 0|1       before initialisation: fmi3SetBoolean (e.g. BusNotifications)
 *   tx ID HEX         queue a CAN Transmit operation (11-bit ID; HEX the data, '-' for none)
 *   txext ID HEX      the same with Ide = TRUE (29-bit ID)
 *   raw HEX           queue raw bytes (a malformed operation, to provoke a Format Error)
 *   confirm ID        queue a Confirm operation (the bus acknowledging a frame)
 *   buserror ID CODE FLAG SENDER   queue a Bus Error operation
 *   int VR V          fmi3SetInt32 now (a discrete input)
 *   get VR            fmi3GetFloat64 now: prints "f64 T VR VALUE"
 *   event             Event Mode now: Rx_Data + Rx_Clock with what is queued, then collect Tx
 *   step H            advance H seconds with fmi3DoStep, entering Event Mode where needed
 * Output, one line per Bus Operation the FMU sends, with the time:
 *   op T transmit ID IDE RTR HEX | op T confirm ID | op T arblost ID
 *   op T buserror ID CODE FLAG SENDER | op T status KIND | op T config KIND HEX
 *   op T wakeup | op T formaterror HEX | op T fdtransmit ID HEX | op T xltransmit ID HEX
 * plus "event T WHY" when the importer enters Event Mode (WHY: init; rx for a script
 * "event"; step when fmi3DoStep asked for it, or a Clock or nextEventTime was due) and
 * "end T" at the end. Errors go to stderr with exit status 1. */
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"

#define MAX_LINES 100000
#define MAX_OPS 65536
#define EPS 1e-12

static void die(const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    fprintf(stderr, "importer: ");
    vfprintf(stderr, fmt, ap);
    fprintf(stderr, "\n");
    va_end(ap);
    exit(1);
}

/* the FMI functions, looked up by name in the shared library */
static void *lib;
static void *sym(const char *name)
{
    void *f = dlsym(lib, name);
    if (!f)
        die("symbol %s missing", name);
    return f;
}

static fmi3Instance inst;
static fmi3ValueReference vr_rxd, vr_rxc, vr_txd, vr_txc;
static int tx_timed;
static double now;
static int in_event;
static double tx_due = INFINITY;   /* timed Tx_Clock: when it ticks next */
static double next_event = INFINITY;

static fmi3InstantiateCoSimulationTYPE *p_inst;
static fmi3EnterInitializationModeTYPE *p_enter_init;
static fmi3ExitInitializationModeTYPE *p_exit_init;
static fmi3EnterEventModeTYPE *p_enter_event;
static fmi3EnterStepModeTYPE *p_enter_step;
static fmi3UpdateDiscreteStatesTYPE *p_uds;
static fmi3DoStepTYPE *p_step;
static fmi3SetBinaryTYPE *p_set_bin;
static fmi3GetBinaryTYPE *p_get_bin;
static fmi3SetClockTYPE *p_set_clock;
static fmi3GetClockTYPE *p_get_clock;
static fmi3GetIntervalDecimalTYPE *p_interval;
static fmi3SetBooleanTYPE *p_set_bool;
static fmi3SetInt32TYPE *p_set_int;
static fmi3GetFloat64TYPE *p_get_f64;
static fmi3TerminateTYPE *p_terminate;
static fmi3FreeInstanceTYPE *p_free;

static void check(fmi3Status s, const char *what)
{
    if (s == fmi3Warning)
        fprintf(stderr, "importer: %s returned fmi3Warning\n", what);
    else if (s != fmi3OK)
        die("%s returned status %d at t=%.9f", what, (int)s, now);
}

static void log_message(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category,
                        fmi3String message)
{
    (void)env;
    fprintf(stderr, "fmu [%d] %s: %s\n", (int)status, category ? category : "", message);
}

/* little-endian fields (the standard: numbers are little-endian) */
static uint32_t le32(const uint8_t *p) { return p[0] | p[1] << 8 | p[2] << 16 | (uint32_t)p[3] << 24; }
static uint16_t le16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }
static void put32(uint8_t *p, uint32_t v) { p[0] = v; p[1] = v >> 8; p[2] = v >> 16; p[3] = v >> 24; }
static void put16(uint8_t *p, uint16_t v) { p[0] = v; p[1] = v >> 8; }

static void hex(const uint8_t *p, size_t n)
{
    if (n == 0)
        printf("-");
    for (size_t i = 0; i < n; i++)
        printf("%02x", p[i]);
}

/* the operations to deliver at the next "event" */
static uint8_t rx_buf[MAX_OPS];
static size_t rx_len;

static uint8_t *rx_reserve(size_t n)
{
    if (rx_len + n > sizeof rx_buf)
        die("Rx buffer full");
    uint8_t *p = rx_buf + rx_len;
    rx_len += n;
    return p;
}

static size_t parse_hex(const char *s, uint8_t *out, size_t max)
{
    size_t n = 0;
    if (strcmp(s, "-") == 0)
        return 0;
    if (strlen(s) % 2)
        die("odd hex string %s", s);
    for (; s[0] && s[1]; s += 2) {
        unsigned v;
        if (n >= max || sscanf(s, "%2x", &v) != 1)
            die("bad hex data");
        out[n++] = (uint8_t)v;
    }
    return n;
}

static void queue_transmit(uint32_t id, int ide, const char *data)
{
    uint8_t payload[64];
    size_t dl = parse_hex(data, payload, sizeof payload);
    uint8_t *p = rx_reserve(16 + dl);
    put32(p, 0x10);              /* CAN Transmit */
    put32(p + 4, 16 + dl);       /* total length */
    put32(p + 8, id);
    p[12] = ide ? 1 : 0;         /* Ide */
    p[13] = 0;                   /* Rtr */
    put16(p + 14, (uint16_t)dl);
    memcpy(p + 16, payload, dl);
}

static void queue_confirm(uint32_t id)
{
    uint8_t *p = rx_reserve(12);
    put32(p, 0x20);
    put32(p + 4, 12);
    put32(p + 8, id);
}

static void queue_bus_error(uint32_t id, unsigned code, unsigned flag, unsigned sender)
{
    uint8_t *p = rx_reserve(15);
    put32(p, 0x31);
    put32(p + 4, 15);
    put32(p + 8, id);
    p[12] = (uint8_t)code;
    p[13] = (uint8_t)flag;
    p[14] = (uint8_t)sender;
}

/* Print every operation in a Tx_Data value; a malformed one is an error. */
static void print_ops(const uint8_t *b, size_t n)
{
    size_t off = 0;
    while (off < n) {
        if (n - off < 8)
            die("Tx_Data: %zu trailing bytes, no operation header", n - off);
        uint32_t code = le32(b + off), len = le32(b + off + 4);
        const uint8_t *p = b + off;
        if (len < 8 || len > n - off)
            die("Tx_Data: operation 0x%x with length %u in %zu bytes", code, len, n - off);
        printf("op %.9f ", now);
        switch (code) {
        case 0x10:
            if (len < 16 || len != 16u + le16(p + 14))
                die("CAN Transmit: length %u, data length %u", len, le16(p + 14));
            if (p[12] > 1 || p[13] > 1)
                die("CAN Transmit: Ide %u, Rtr %u not a boolean", p[12], p[13]);
            printf("transmit %x %u %u ", le32(p + 8), p[12], p[13]);
            hex(p + 16, le16(p + 14));
            break;
        case 0x11:
            if (len < 17 || len != 17u + le16(p + 15))
                die("CAN FD Transmit: bad length %u", len);
            printf("fdtransmit %x ", le32(p + 8));
            hex(p + 17, le16(p + 15));
            break;
        case 0x12:
            if (len < 22 || len != 22u + le16(p + 20))
                die("CAN XL Transmit: bad length %u", len);
            printf("xltransmit %x ", le32(p + 8));
            hex(p + 22, le16(p + 20));
            break;
        case 0x20:
        case 0x30:
            if (len != 12)
                die("operation 0x%x: length %u, not 12", code, len);
            printf("%s %x", code == 0x20 ? "confirm" : "arblost", le32(p + 8));
            break;
        case 0x31:
            if (len != 15)
                die("Bus Error: length %u, not 15", len);
            printf("buserror %x %u %u %u", le32(p + 8), p[12], p[13], p[14]);
            break;
        case 0x40:
            if (len < 9)
                die("Configuration: length %u", len);
            printf("config %u ", p[8]);
            hex(p + 9, len - 9);
            break;
        case 0x41:
            if (len != 9)
                die("Status: length %u, not 9", len);
            printf("status %u", p[8]);
            break;
        case 0x42:
            if (len != 8)
                die("Wakeup: length %u, not 8", len);
            printf("wakeup");
            break;
        case 0x01:
            if (len < 10 || len != 10u + le16(p + 8))
                die("Format Error: bad length %u", len);
            printf("formaterror ");
            hex(p + 10, le16(p + 8));
            break;
        default:
            die("unknown operation code 0x%x (length %u)", code, len);
        }
        printf("\n");
        off += len;
    }
}

static void read_tx_data(void)
{
    size_t size = 0;
    fmi3Binary value = NULL;
    check(p_get_bin(inst, &vr_txd, 1, &size, &value, 1), "fmi3GetBinary(Tx_Data)");
    if (size && !value)
        die("Tx_Data: size %zu with a NULL pointer", size);
    print_ops(value, size);
}

/* Whatever the FMU has to send now. */
static void collect_tx(void)
{
    if (!tx_timed) {
        fmi3Clock active = fmi3ClockInactive;
        check(p_get_clock(inst, &vr_txc, 1, &active), "fmi3GetClock(Tx_Clock)");
        if (active)
            read_tx_data();
        return;
    }
    fmi3Float64 interval = 0;
    fmi3IntervalQualifier q = fmi3IntervalNotYetKnown;
    check(p_interval(inst, &vr_txc, 1, &interval, &q), "fmi3GetIntervalDecimal(Tx_Clock)");
    if (q == fmi3IntervalChanged)
        tx_due = now + interval;
    if (tx_due <= now + EPS) {
        fmi3Clock on = fmi3ClockActive;
        tx_due = INFINITY;
        check(p_set_clock(inst, &vr_txc, 1, &on), "fmi3SetClock(Tx_Clock)");
        read_tx_data();
        check(p_interval(inst, &vr_txc, 1, &interval, &q), "fmi3GetIntervalDecimal(Tx_Clock)");
        if (q == fmi3IntervalChanged)
            tx_due = now + interval;
    }
}

static void update_discrete_states(void)
{
    for (int i = 0; i < 100; i++) {
        fmi3Boolean again = fmi3False, stop = fmi3False, nom = fmi3False, val = fmi3False;
        fmi3Boolean defined = fmi3False;
        fmi3Float64 t_next = 0;
        check(p_uds(inst, &again, &stop, &nom, &val, &defined, &t_next), "fmi3UpdateDiscreteStates");
        if (stop)
            die("the FMU asked to terminate at t=%.9f", now);
        next_event = defined ? t_next : INFINITY;
        collect_tx();
        if (!again)
            return;
    }
    die("no event iteration fixpoint after 100 rounds");
}

static void enter_event(const char *why)
{
    if (!in_event) {
        check(p_enter_event(inst), "fmi3EnterEventMode");
        in_event = 1;
    }
    printf("event %.9f %s\n", now, why);
    collect_tx();
}

static void deliver(void)
{
    enter_event("rx");
    if (rx_len) {
        size_t size = rx_len;
        fmi3Binary value = rx_buf;
        fmi3Clock on = fmi3ClockActive;
        check(p_set_bin(inst, &vr_rxd, 1, &size, &value, 1), "fmi3SetBinary(Rx_Data)");
        check(p_set_clock(inst, &vr_rxc, 1, &on), "fmi3SetClock(Rx_Clock)");
        rx_len = 0;
        collect_tx();
    }
    update_discrete_states();
}

static void advance(double h)
{
    double target = now + h;
    while (now < target - EPS) {
        double to = target;
        if (tx_due < to)
            to = tx_due;
        if (next_event < to)
            to = next_event;
        if (to <= now + EPS)
            to = now + 1e-9;   /* a due time in the past: step the least we can */
        if (in_event) {
            check(p_enter_step(inst), "fmi3EnterStepMode");
            in_event = 0;
        }
        fmi3Boolean need = fmi3False, stop = fmi3False, early = fmi3False;
        fmi3Float64 last = now;
        check(p_step(inst, now, to - now, fmi3True, &need, &stop, &early, &last), "fmi3DoStep");
        if (stop)
            die("the FMU asked to terminate at t=%.9f", last);
        now = early ? last : to;
        if (need || now >= tx_due - EPS || now >= next_event - EPS) {
            if (now >= next_event - EPS)
                next_event = INFINITY;
            enter_event("step");
            update_discrete_states();
        }
    }
}

int main(int argc, char **argv)
{
    if (argc != 9)
        die("usage: importer LIB TOKEN RESOURCES RX_DATA RX_CLOCK TX_DATA TX_CLOCK triggered|timed");
    lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib)
        die("dlopen: %s", dlerror());
    vr_rxd = (fmi3ValueReference)strtoul(argv[4], NULL, 0);
    vr_rxc = (fmi3ValueReference)strtoul(argv[5], NULL, 0);
    vr_txd = (fmi3ValueReference)strtoul(argv[6], NULL, 0);
    vr_txc = (fmi3ValueReference)strtoul(argv[7], NULL, 0);
    if (strcmp(argv[8], "triggered") == 0)
        tx_timed = 0;
    else if (strcmp(argv[8], "timed") == 0)
        tx_timed = 1;
    else
        die("TX_MODE must be triggered or timed");

    p_inst = (fmi3InstantiateCoSimulationTYPE *)sym("fmi3InstantiateCoSimulation");
    p_enter_init = (fmi3EnterInitializationModeTYPE *)sym("fmi3EnterInitializationMode");
    p_exit_init = (fmi3ExitInitializationModeTYPE *)sym("fmi3ExitInitializationMode");
    p_enter_event = (fmi3EnterEventModeTYPE *)sym("fmi3EnterEventMode");
    p_enter_step = (fmi3EnterStepModeTYPE *)sym("fmi3EnterStepMode");
    p_uds = (fmi3UpdateDiscreteStatesTYPE *)sym("fmi3UpdateDiscreteStates");
    p_step = (fmi3DoStepTYPE *)sym("fmi3DoStep");
    p_set_bin = (fmi3SetBinaryTYPE *)sym("fmi3SetBinary");
    p_get_bin = (fmi3GetBinaryTYPE *)sym("fmi3GetBinary");
    p_set_clock = (fmi3SetClockTYPE *)sym("fmi3SetClock");
    p_get_clock = (fmi3GetClockTYPE *)sym("fmi3GetClock");
    p_interval = (fmi3GetIntervalDecimalTYPE *)sym("fmi3GetIntervalDecimal");
    p_set_bool = (fmi3SetBooleanTYPE *)sym("fmi3SetBoolean");
    p_set_int = (fmi3SetInt32TYPE *)sym("fmi3SetInt32");
    p_get_f64 = (fmi3GetFloat64TYPE *)sym("fmi3GetFloat64");
    p_terminate = (fmi3TerminateTYPE *)sym("fmi3Terminate");
    p_free = (fmi3FreeInstanceTYPE *)sym("fmi3FreeInstance");

    /* read the script first: its "bool" lines go before initialisation */
    static char *lines[MAX_LINES];
    int n = 0;
    char buf[1024];
    while (n < MAX_LINES && fgets(buf, sizeof buf, stdin)) {
        char *c = strchr(buf, '#');
        if (c)
            *c = 0;
        buf[strcspn(buf, "\r\n")] = 0;
        lines[n++] = strdup(buf);
    }

    inst = p_inst("importer", argv[2], argv[3], fmi3False, fmi3True, fmi3True, fmi3False, NULL, 0,
                  NULL, log_message, NULL);
    if (!inst)
        die("fmi3InstantiateCoSimulation returned NULL");
    for (int i = 0; i < n; i++) {
        unsigned vr, v;
        if (sscanf(lines[i], " bool %u %u", &vr, &v) == 2) {
            fmi3ValueReference r = vr;
            fmi3Boolean b = v ? fmi3True : fmi3False;
            check(p_set_bool(inst, &r, 1, &b, 1), "fmi3SetBoolean");
        }
    }
    check(p_enter_init(inst, fmi3False, 0.0, 0.0, fmi3False, 0.0), "fmi3EnterInitializationMode");
    check(p_exit_init(inst), "fmi3ExitInitializationMode");
    in_event = 1;   /* with eventModeUsed the FMU is in Event Mode after initialisation */
    enter_event("init");
    update_discrete_states();

    for (int i = 0; i < n; i++) {
        char cmd[32], a[512], b[512];
        unsigned id, c1, c2, c3;
        double h;
        int k = sscanf(lines[i], " %31s %511s %511s", cmd, a, b);
        if (k <= 0 || strcmp(cmd, "bool") == 0)
            continue;
        if (strcmp(cmd, "tx") == 0 && k == 3 && sscanf(a, "%x", &id) == 1)
            queue_transmit(id, 0, b);
        else if (strcmp(cmd, "txext") == 0 && k == 3 && sscanf(a, "%x", &id) == 1)
            queue_transmit(id, 1, b);
        else if (strcmp(cmd, "confirm") == 0 && k >= 2 && sscanf(a, "%x", &id) == 1)
            queue_confirm(id);
        else if (strcmp(cmd, "buserror") == 0 &&
                 sscanf(lines[i], " %*s %x %u %u %u", &id, &c1, &c2, &c3) == 4)
            queue_bus_error(id, c1, c2, c3);
        else if (strcmp(cmd, "int") == 0 && sscanf(lines[i], " %*s %u %d", &c1, (int *)&c2) == 2) {
            fmi3ValueReference r = c1;
            fmi3Int32 v = (fmi3Int32)(int)c2;
            check(p_set_int(inst, &r, 1, &v, 1), "fmi3SetInt32");
        } else if (strcmp(cmd, "get") == 0 && sscanf(lines[i], " %*s %u", &c1) == 1) {
            fmi3ValueReference r = c1;
            fmi3Float64 v = 0;
            check(p_get_f64(inst, &r, 1, &v, 1), "fmi3GetFloat64");
            printf("f64 %.9f %u %.17g\n", now, c1, v);
        } else if (strcmp(cmd, "raw") == 0 && k >= 2) {
            uint8_t tmp[512];
            size_t m = parse_hex(a, tmp, sizeof tmp);
            memcpy(rx_reserve(m), tmp, m);
        } else if (strcmp(cmd, "event") == 0)
            deliver();
        else if (strcmp(cmd, "step") == 0 && k >= 2 && sscanf(a, "%lf", &h) == 1)
            advance(h);
        else
            die("script line %d: cannot parse '%s'", i + 1, lines[i]);
        fflush(stdout);
    }
    printf("end %.9f\n", now);
    check(p_terminate(inst), "fmi3Terminate");
    p_free(inst);
    return 0;
}
