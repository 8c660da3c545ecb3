/* Test-only exports of the C stand-in (device.h keeps its functions hidden), for ctypes. */
#include <string.h>

#include "device.h"

#define EXPORT __attribute__((visibility("default")))

EXPORT size_t shim_config_size(void) { return sizeof(DeviceConfig); }
EXPORT int shim_n_params(void) { return ARM_N_PARAMS; }

/* p NULL: the FMU's defaults (arm_params.h) */
EXPORT Device *shim_new(const DeviceConfig *cfg, const double *p) {
    ArmConst c;
    arm_lump(p ? p : arm_param_default, &c);
    return device_new(cfg, &c);
}

EXPORT void shim_set_arm(Device *d, const double *p) {
    ArmConst c;
    arm_lump(p, &c);
    device_set_arm(d, &c);
}

EXPORT void shim_free(Device *d) { device_free(d); }
EXPORT void shim_power_on(Device *d, double t) { device_power_on(d, t); }
EXPORT void shim_advance(Device *d, double t) { device_advance(d, t); }
EXPORT double shim_next_event(Device *d) { return device_next_event(d); }
EXPORT void shim_fault(Device *d, int drive, unsigned code) { device_fault(d, drive, (uint16_t)code); }
EXPORT double shim_plant_time(Device *d) { return device_plant_time(d); }
EXPORT int shim_failed(Device *d) { return device_failed(d); }
EXPORT void shim_truth(Device *d, double x[ARM_NX], double tau[ARM_NU]) { device_truth(d, x, tau); }

EXPORT void shim_receive(Device *d, double t, unsigned id, int len, const unsigned char *data) {
    DeviceFrame f;
    f.id = id;
    f.len = (uint8_t)len;
    memset(f.data, 0, sizeof(f.data));
    memcpy(f.data, data, (size_t)(len > 8 ? 8 : len));
    device_receive(d, t, &f);
}

/* The next frame as id, len, data[8]; 0 when none. */
EXPORT int shim_take(Device *d, unsigned *id, int *len, unsigned char data[8]) {
    DeviceFrame f;
    if (!device_take(d, &f)) return 0;
    *id = f.id;
    *len = f.len;
    memcpy(data, f.data, 8);
    return 1;
}
