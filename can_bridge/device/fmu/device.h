/* The stand-in arm's bus side in C: three CiA 402 drives (nodes 1-3), three AS5045 encoder
 * boards (0x11-0x13) and the bench node (0x20) around the arm's physics (model.h), frame for
 * frame what can_bridge/device/plant_node.py does (docs/can.md). No FMI and no LS-BUS here:
 * fmi3_bus.c puts this behind an FMI-LS-BUS CAN network terminal.
 *
 * Time is the importer's: device_advance(t) runs heartbeats and watchdogs up to t [s]; the
 * physics advances one period per SYNC (the plant's clock, as in plant_node.py).
 * Frames out are queued in the order the device puts them on the bus; device_take() pops. */
#ifndef ARM_DEVICE_H
#define ARM_DEVICE_H

#include <stdint.h>
#include "model.h"

#if defined __GNUC__ && __GNUC__ >= 4
#pragma GCC visibility push(hidden)
#endif

typedef struct {
    double period;            /* s per SYNC (one physics period) */
    double sync_timeout;      /* s, watchdog with 0x1006 = 0 */
    int sync_loss_cycles;
    int rpdo_timeout;         /* SYNCs */
    int heartbeat_ms;         /* 0x1017 default of every node */
    int truth_stream;         /* bench 0x2002 default */
    int delayed;              /* setpoint timing: 0 ideal, 1 delayed (bench 0x2003) */
    int answer_order;         /* 0 arbitration, 1 encoders-first, 2 interleaved */
    int can_reset;            /* bench 0x200A */
    int max_torque;           /* per mille, 0x6072 default */
    double encoder_offsets[3];/* rad */
    double x0[ARM_NX];        /* bench x0 (0x2001) */
} DeviceConfig;

typedef struct Device Device;

/* Fault injection inputs, acted out at each SYNC while set (where plant_node.py's
 * drive_hook and Encoders.hook act). Per drive i / encoder i (0..2). */
typedef struct {
    int32_t fault_code[3];    /* drive faults (if not in Fault) with this EMCY code; 0: none */
    int32_t fault_silent[3];  /* 1: that fault without the EMCY (statusword only) */
    int32_t rogue_on[3];      /* 1: the drive applies and reports rogue[i] whatever it was sent */
    int32_t rogue[3];         /* per mille */
    int32_t status_mask[3];   /* SSI status bits overridden (0x20 OCF .. 0x02 MAG_DEC) */
    int32_t status[3];        /* their values */
    int32_t parity[3];        /* 1: the parity bit is wrong */
} DeviceFaults;
#define DEVICE_N_FAULTS 21

/* A frame on the bus: 11-bit id, 0..8 data bytes. */
typedef struct { uint32_t id; uint8_t len; uint8_t data[8]; } DeviceFrame;

/* NULL: out of memory, or a configuration PlantNode / ArmFMU refuse (period not a positive
 * multiple of ARM_INTERNAL_STEP, sync_timeout <= 0, sync_loss_cycles or rpdo_timeout < 1,
 * heartbeat_ms not 1..65535, answer_order not 0..2, max_torque not 0..65535, x0 not finite). */
Device *device_new(const DeviceConfig *cfg, const ArmConst *arm);
void device_free(Device *d);
/* Power-on: boot-up messages of every node, NMT pre-operational, x0 sampled. */
void device_power_on(Device *d, double t);
/* A frame the device's controllers receive at time t (SYNC, RPDO1, NMT, SDO requests,
 * the master's heartbeat); runs device_advance(t) first. Other identifiers are ignored, as
 * the Python stand-in's bus filters drop them; a SYNC or RPDO1 of the wrong length counts
 * as a bad frame (bench 0x2009). */
void device_receive(Device *d, double t, const DeviceFrame *f);
/* Time passes to t: heartbeat producers, SYNC and heartbeat-consumer watchdogs. */
void device_advance(Device *d, double t);
/* The next frame the device transmits; 0 when none is queued. */
int device_take(Device *d, DeviceFrame *f);
/* The earliest time a frame is due without input (heartbeat, watchdog), or +inf. */
double device_next_event(const Device *d);
/* Ground truth of the last SYNC: state after it, torque applied over the period [N m]. */
void device_truth(const Device *d, double x[ARM_NX], double tau[ARM_NU]);
/* Physics parameters changed: the arm's constants, used from the next bench reset (0x2000)
 * or power-on on, as the FMU applies parameters at its reset. */
void device_set_arm(Device *d, const ArmConst *arm);
/* Fault injection from the importer's side: drive 1..3 faults with EMCY code. */
void device_fault(Device *d, int drive, uint16_t code);
/* The fault inputs from now on (copied). */
void device_set_faults(Device *d, const DeviceFaults *f);
/* Drive i (0..2): its error code 0x603F while in Fault, else 0. */
int device_drive_error(const Device *d, int i);
/* Drive i: the torque it was sent at the last SYNC, after its own limits [per mille]. */
int device_drive_commanded(const Device *d, int i);
/* Bit i set: drive i went to Fault by its fault input at the last SYNC (it was not in Fault
 * when the input acted; the harness records the injection from this). */
int device_injected(const Device *d);
/* The plant's time [s]: SYNC steps since the last reset times the period (bench 0x2004). */
double device_plant_time(const Device *d);
/* SYNCs since the last bench reset (0: the sample-only SYNC) and the last SYNC's counter. */
void device_sync_state(const Device *d, int32_t *k, int32_t *counter);
/* 1 once the physics refused a step (D(theta) not positive definite, a non-finite state):
 * the drives fault (EMCY 0x5000 "plant") and SYNC, RPDO1 and the master's heartbeat are no
 * longer answered, as the Python stand-in's hot loop ends there; else 0. */
int device_failed(const Device *d);

#if defined __GNUC__ && __GNUC__ >= 4
#pragma GCC visibility pop
#endif

#endif
