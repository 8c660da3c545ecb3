/* FMI 3.0 Co-Simulation interface of the three-link arm (physics in model.c).
 *
 * Value references and defaults come from arm_params.h, which fmus/build.py
 * generates from plants/params.py together with modelDescription.xml.
 * Refused calls (fmi3Error) leave the instance unchanged and usable; the log
 * message says why.
 */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "model.h"

#define UNUSED(x) (void)(x)

typedef enum { MODE_INSTANTIATED, MODE_INIT, MODE_STEP, MODE_TERMINATED } Mode;

/* Everything fmi3GetFMUState captures: plain values, no pointers, so a state is a memcpy. */
typedef struct {
    double p[ARM_N_PARAMS];
    double x0[ARM_NX]; /* q0_1..3, qd0_1..3 (value references ARM_VR_Q0 + 0..5) */
    double x[ARM_NX];
    double u[ARM_NU];
    double startTime;
    int64_t nSteps; /* internal steps since startTime: time = startTime + nSteps h, no drift */
    int32_t mode;
    int32_t reserved;
} ArmData;

typedef struct {
    ArmData d;
    ArmConst c; /* derived from d.p; refreshed whenever d.p may have changed */
    char name[128];
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback logMessage;
    fmi3Boolean loggingOn;
} Instance;

static const char SERIAL_MAGIC[8] = {'H', 'I', 'L', 'A', 'R', 'M', '0', '1'};
#define SERIAL_HEADER 16 /* magic, uint32 ARM_N_PARAMS, uint32 sizeof(ArmData) */

static void logf_(const Instance *S, fmi3Status status, const char *fmt, ...) {
    char buf[1024];
    va_list ap;
    if (!S || !S->logMessage) return;
    /* Errors and warnings are always reported; they are the only reason for the call to fail. */
    if (status == fmi3OK && !S->loggingOn) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    S->logMessage(S->env, status, status >= fmi3Error ? "logStatusError" : "logStatusWarning", buf);
}

static double now(const Instance *S) {
    return S->d.startTime + (double)S->d.nSteps * ARM_INTERNAL_STEP;
}

static void set_start_values(Instance *S) {
    memset(&S->d, 0, sizeof(S->d));
    memcpy(S->d.p, arm_param_default, sizeof(S->d.p));
    memcpy(S->d.x0, arm_start_default, sizeof(S->d.x0));
    memcpy(S->d.x, S->d.x0, sizeof(S->d.x));
    S->d.mode = MODE_INSTANTIATED;
    arm_lump(S->d.p, &S->c);
}

/* Name of a Float64 variable for messages (names from arm_params.h); buf needs 40 chars. */
static const char *vr_name(fmi3ValueReference vr, char *buf) {
    if (vr == ARM_VR_TIME) return "time";
    if (vr >= ARM_VR_TAU && vr < ARM_VR_TAU + ARM_NU) return arm_input_name[vr - ARM_VR_TAU];
    if (vr >= ARM_VR_Y && vr < ARM_VR_Y + ARM_NY) return arm_output_name[vr - ARM_VR_Y];
    if (vr >= ARM_VR_PARAM && vr < ARM_VR_PARAM + ARM_N_PARAMS) return arm_param_name[vr - ARM_VR_PARAM];
    if (vr >= ARM_VR_Q0 && vr < ARM_VR_Q0 + ARM_NX) return arm_start_name[vr - ARM_VR_Q0];
    sprintf(buf, "unknown value reference %u", vr);
    return buf;
}

/* ---- inquire version, logging ------------------------------------------------ */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    Instance *S = (Instance *)instance;
    UNUSED(nCategories);
    UNUSED(categories);
    if (!S) return fmi3Error;
    S->loggingOn = loggingOn;
    return fmi3OK;
}

/* ---- creation and destruction -------------------------------------------------- */

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    UNUSED(instanceName); UNUSED(instantiationToken); UNUSED(resourcePath); UNUSED(visible);
    UNUSED(loggingOn);
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateModelExchange: this FMU supports Co-Simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    Instance *S;
    UNUSED(resourcePath); UNUSED(visible); UNUSED(earlyReturnAllowed);
    UNUSED(requiredIntermediateVariables); UNUSED(nRequiredIntermediateVariables);
    UNUSED(intermediateUpdate);

    if (!instantiationToken || strcmp(instantiationToken, ARM_INSTANTIATION_TOKEN) != 0) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "fmi3InstantiateCoSimulation: instantiationToken does not match this binary "
                       "(modelDescription.xml and binary from different builds)");
        return NULL;
    }
    if (eventModeUsed) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "fmi3InstantiateCoSimulation: eventModeUsed requested but hasEventMode=\"false\"");
        return NULL;
    }
    S = (Instance *)calloc(1, sizeof(Instance));
    if (!S) return NULL;
    snprintf(S->name, sizeof(S->name), "%s", instanceName ? instanceName : "three_link_arm");
    S->env = instanceEnvironment;
    S->logMessage = logMessage;
    S->loggingOn = loggingOn;
    set_start_values(S);
    return S;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible,
                                               fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    UNUSED(instanceName); UNUSED(instantiationToken); UNUSED(resourcePath); UNUSED(visible);
    UNUSED(loggingOn); UNUSED(clockUpdate); UNUSED(lockPreemption); UNUSED(unlockPreemption);
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: this FMU supports Co-Simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) { free(instance); }

/* ---- initialization, termination, reset ---------------------------------------- */

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    Instance *S = (Instance *)instance;
    UNUSED(toleranceDefined); UNUSED(tolerance); UNUSED(stopTimeDefined); UNUSED(stopTime);
    if (!S) return fmi3Error;
    if (S->d.mode != MODE_INSTANTIATED) {
        logf_(S, fmi3Error, "fmi3EnterInitializationMode: only allowed after instantiation or fmi3Reset");
        return fmi3Error;
    }
    if (!isfinite(startTime)) {
        logf_(S, fmi3Error, "fmi3EnterInitializationMode: startTime %g is not finite", startTime);
        return fmi3Error;
    }
    S->d.startTime = startTime;
    S->d.nSteps = 0;
    S->d.mode = MODE_INIT;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    Instance *S = (Instance *)instance;
    const char *why;
    double xdot[ARM_NX];
    ArmConst c;
    int bad;
    if (!S) return fmi3Error;
    if (S->d.mode != MODE_INIT) {
        logf_(S, fmi3Error, "fmi3ExitInitializationMode: not in Initialization Mode");
        return fmi3Error;
    }
    bad = arm_check_params(S->d.p, &why);
    if (bad >= 0) {
        logf_(S, fmi3Error, "fmi3ExitInitializationMode: parameter %s = %g %s",
              arm_param_name[bad], S->d.p[bad], why);
        return fmi3Error;
    }
    arm_lump(S->d.p, &c);
    if (arm_derivatives(&c, S->d.x0, S->d.u, xdot)) {
        logf_(S, fmi3Error, "fmi3ExitInitializationMode: mass matrix D(theta) is not positive "
              "definite at the start state with these parameters");
        return fmi3Error;
    }
    S->c = c;
    memcpy(S->d.x, S->d.x0, sizeof(S->d.x));
    S->d.mode = MODE_STEP;
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    logf_((Instance *)instance, fmi3Error, "fmi3EnterEventMode: this FMU has no Event Mode");
    return fmi3Error;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    Instance *S = (Instance *)instance;
    if (!S) return fmi3Error;
    S->d.mode = MODE_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    Instance *S = (Instance *)instance;
    if (!S) return fmi3Error;
    set_start_values(S);
    return fmi3OK;
}

/* ---- Float64 access --------------------------------------------------------------- */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    Instance *S = (Instance *)instance;
    double y[ARM_NY];
    int have_y = 0;
    size_t i;
    char buf[40];
    if (!S) return fmi3Error;
    if (nValues != nValueReferences) {
        logf_(S, fmi3Error, "fmi3GetFloat64: nValues (%zu) != nValueReferences (%zu); all variables are scalars",
              nValues, nValueReferences);
        return fmi3Error;
    }
    for (i = 0; i < nValueReferences; i++) {
        const fmi3ValueReference vr = valueReferences[i];
        if (vr == ARM_VR_TIME) {
            values[i] = now(S);
        } else if (vr >= ARM_VR_TAU && vr < ARM_VR_TAU + ARM_NU) {
            values[i] = S->d.u[vr - ARM_VR_TAU];
        } else if (vr >= ARM_VR_Y && vr < ARM_VR_Y + ARM_NY) {
            if (!have_y) {
                if (S->d.mode == MODE_STEP || S->d.mode == MODE_TERMINATED) {
                    arm_outputs(&S->c, S->d.x, y);
                } else { /* before initialization ends, outputs follow the start values */
                    ArmConst c;
                    arm_lump(S->d.p, &c);
                    arm_outputs(&c, S->d.x0, y);
                }
                have_y = 1;
            }
            values[i] = y[vr - ARM_VR_Y];
        } else if (vr >= ARM_VR_PARAM && vr < ARM_VR_PARAM + ARM_N_PARAMS) {
            values[i] = S->d.p[vr - ARM_VR_PARAM];
        } else if (vr >= ARM_VR_Q0 && vr < ARM_VR_Q0 + ARM_NX) {
            values[i] = S->d.x0[vr - ARM_VR_Q0];
        } else {
            logf_(S, fmi3Error, "fmi3GetFloat64: %s", vr_name(vr, buf));
            return fmi3Error;
        }
    }
    return fmi3OK;
}

/* Where a settable variable lives, or NULL (with a message) if it cannot be set now. */
static double *settable(Instance *S, fmi3ValueReference vr) {
    char buf[40];
    const int fixed_ok = S->d.mode == MODE_INSTANTIATED || S->d.mode == MODE_INIT;
    if (S->d.mode == MODE_TERMINATED) {
        logf_(S, fmi3Error, "fmi3SetFloat64: %s: instance is terminated (call fmi3Reset)", vr_name(vr, buf));
        return NULL;
    }
    if (vr >= ARM_VR_TAU && vr < ARM_VR_TAU + ARM_NU) return &S->d.u[vr - ARM_VR_TAU];
    if ((vr >= ARM_VR_PARAM && vr < ARM_VR_PARAM + ARM_N_PARAMS) ||
        (vr >= ARM_VR_Q0 && vr < ARM_VR_Q0 + ARM_NX)) {
        if (!fixed_ok) {
            logf_(S, fmi3Error, "fmi3SetFloat64: %s is a fixed parameter; set it before "
                  "fmi3ExitInitializationMode (after fmi3Reset)", vr_name(vr, buf));
            return NULL;
        }
        if (vr < ARM_VR_PARAM + ARM_N_PARAMS) return &S->d.p[vr - ARM_VR_PARAM];
        return &S->d.x0[vr - ARM_VR_Q0];
    }
    if (vr == ARM_VR_TIME || (vr >= ARM_VR_Y && vr < ARM_VR_Y + ARM_NY)) {
        logf_(S, fmi3Error, "fmi3SetFloat64: %s cannot be set (not an input or parameter)", vr_name(vr, buf));
        return NULL;
    }
    logf_(S, fmi3Error, "fmi3SetFloat64: %s", vr_name(vr, buf));
    return NULL;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    Instance *S = (Instance *)instance;
    size_t i;
    char buf[40];
    if (!S) return fmi3Error;
    if (nValues != nValueReferences) {
        logf_(S, fmi3Error, "fmi3SetFloat64: nValues (%zu) != nValueReferences (%zu); all variables are scalars",
              nValues, nValueReferences);
        return fmi3Error;
    }
    /* Check everything first so that a refused call changes nothing. */
    for (i = 0; i < nValueReferences; i++) {
        double *dst = settable(S, valueReferences[i]);
        if (!dst) return fmi3Error;
        if (!isfinite(values[i])) {
            logf_(S, fmi3Error, "fmi3SetFloat64: %s = %g refused: not a finite number (keeps %.17g)",
                  vr_name(valueReferences[i], buf), values[i], *dst);
            return fmi3Error;
        }
    }
    for (i = 0; i < nValueReferences; i++) *settable(S, valueReferences[i]) = values[i];
    return fmi3OK;
}

/* ---- the other types: this FMU has only Float64 variables ------------------------------ */

#define NO_VARIABLES_OF_TYPE(fname, ctype, qual)                                                 \
    fmi3Status fname(fmi3Instance instance, const fmi3ValueReference valueReferences[],          \
                     size_t nValueReferences, qual ctype values[], size_t nValues) {              \
        UNUSED(values); UNUSED(nValues);                                                           \
        if (nValueReferences == 0) return fmi3OK;                                                  \
        logf_((Instance *)instance, fmi3Error, #fname ": no variable of this type (vr %u)",        \
              valueReferences[0]);                                                                 \
        return fmi3Error;                                                                          \
    }

NO_VARIABLES_OF_TYPE(fmi3GetFloat32, fmi3Float32, )
NO_VARIABLES_OF_TYPE(fmi3GetInt8, fmi3Int8, )
NO_VARIABLES_OF_TYPE(fmi3GetUInt8, fmi3UInt8, )
NO_VARIABLES_OF_TYPE(fmi3GetInt16, fmi3Int16, )
NO_VARIABLES_OF_TYPE(fmi3GetUInt16, fmi3UInt16, )
NO_VARIABLES_OF_TYPE(fmi3GetInt32, fmi3Int32, )
NO_VARIABLES_OF_TYPE(fmi3GetUInt32, fmi3UInt32, )
NO_VARIABLES_OF_TYPE(fmi3GetInt64, fmi3Int64, )
NO_VARIABLES_OF_TYPE(fmi3GetUInt64, fmi3UInt64, )
NO_VARIABLES_OF_TYPE(fmi3GetBoolean, fmi3Boolean, )
NO_VARIABLES_OF_TYPE(fmi3GetString, fmi3String, )
NO_VARIABLES_OF_TYPE(fmi3SetFloat32, fmi3Float32, const)
NO_VARIABLES_OF_TYPE(fmi3SetInt8, fmi3Int8, const)
NO_VARIABLES_OF_TYPE(fmi3SetUInt8, fmi3UInt8, const)
NO_VARIABLES_OF_TYPE(fmi3SetInt16, fmi3Int16, const)
NO_VARIABLES_OF_TYPE(fmi3SetUInt16, fmi3UInt16, const)
NO_VARIABLES_OF_TYPE(fmi3SetInt32, fmi3Int32, const)
NO_VARIABLES_OF_TYPE(fmi3SetUInt32, fmi3UInt32, const)
NO_VARIABLES_OF_TYPE(fmi3SetInt64, fmi3Int64, const)
NO_VARIABLES_OF_TYPE(fmi3SetUInt64, fmi3UInt64, const)
NO_VARIABLES_OF_TYPE(fmi3SetBoolean, fmi3Boolean, const)
NO_VARIABLES_OF_TYPE(fmi3SetString, fmi3String, const)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    UNUSED(valueSizes); UNUSED(values); UNUSED(nValues);
    if (nValueReferences == 0) return fmi3OK;
    logf_((Instance *)instance, fmi3Error, "fmi3GetBinary: no variable of this type (vr %u)", valueReferences[0]);
    return fmi3Error;
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, const size_t valueSizes[], const fmi3Binary values[],
                         size_t nValues) {
    UNUSED(valueSizes); UNUSED(values); UNUSED(nValues);
    if (nValueReferences == 0) return fmi3OK;
    logf_((Instance *)instance, fmi3Error, "fmi3SetBinary: no variable of this type (vr %u)", valueReferences[0]);
    return fmi3Error;
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, fmi3Clock values[]) {
    UNUSED(values);
    if (nValueReferences == 0) return fmi3OK;
    logf_((Instance *)instance, fmi3Error, "fmi3GetClock: no clocks (vr %u)", valueReferences[0]);
    return fmi3Error;
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, const fmi3Clock values[]) {
    UNUSED(values);
    if (nValueReferences == 0) return fmi3OK;
    logf_((Instance *)instance, fmi3Error, "fmi3SetClock: no clocks (vr %u)", valueReferences[0]);
    return fmi3Error;
}

/* ---- FMU state ------------------------------------------------------------------ */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    Instance *S = (Instance *)instance;
    if (!S || !FMUState) return fmi3Error;
    if (!*FMUState) {
        *FMUState = malloc(sizeof(ArmData));
        if (!*FMUState) {
            logf_(S, fmi3Error, "fmi3GetFMUState: out of memory");
            return fmi3Error;
        }
    }
    memcpy(*FMUState, &S->d, sizeof(ArmData));
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    Instance *S = (Instance *)instance;
    if (!S) return fmi3Error;
    if (!FMUState) {
        logf_(S, fmi3Error, "fmi3SetFMUState: FMUState is NULL");
        return fmi3Error;
    }
    memcpy(&S->d, FMUState, sizeof(ArmData));
    arm_lump(S->d.p, &S->c);
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    UNUSED(instance);
    if (FMUState) {
        free(*FMUState);
        *FMUState = NULL;
    }
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    UNUSED(instance); UNUSED(FMUState);
    if (!size) return fmi3Error;
    *size = SERIAL_HEADER + sizeof(ArmData);
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    Instance *S = (Instance *)instance;
    const uint32_t np = ARM_N_PARAMS, nd = (uint32_t)sizeof(ArmData);
    if (!S) return fmi3Error;
    if (!FMUState || !serializedState || size < SERIAL_HEADER + sizeof(ArmData)) {
        logf_(S, fmi3Error, "fmi3SerializeFMUState: need a state and a buffer of %zu bytes, got %zu",
              SERIAL_HEADER + sizeof(ArmData), size);
        return fmi3Error;
    }
    memcpy(serializedState, SERIAL_MAGIC, 8);
    memcpy(serializedState + 8, &np, 4);
    memcpy(serializedState + 12, &nd, 4);
    memcpy(serializedState + SERIAL_HEADER, FMUState, sizeof(ArmData));
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    Instance *S = (Instance *)instance;
    uint32_t np, nd;
    ArmData d;
    int j;
    if (!S) return fmi3Error;
    if (!serializedState || !FMUState || size != SERIAL_HEADER + sizeof(ArmData) ||
        memcmp(serializedState, SERIAL_MAGIC, 8) != 0) {
        logf_(S, fmi3Error, "fmi3DeserializeFMUState: not a serialized state of this FMU "
              "(expected %zu bytes starting with HILARM01, got %zu bytes)", SERIAL_HEADER + sizeof(ArmData), size);
        return fmi3Error;
    }
    memcpy(&np, serializedState + 8, 4);
    memcpy(&nd, serializedState + 12, 4);
    if (np != ARM_N_PARAMS || nd != sizeof(ArmData)) {
        logf_(S, fmi3Error, "fmi3DeserializeFMUState: state has %u parameters / %u bytes, this FMU %u / %zu",
              np, nd, (unsigned)ARM_N_PARAMS, sizeof(ArmData));
        return fmi3Error;
    }
    memcpy(&d, serializedState + SERIAL_HEADER, sizeof(ArmData));
    if (d.mode < MODE_INSTANTIATED || d.mode > MODE_TERMINATED) {
        logf_(S, fmi3Error, "fmi3DeserializeFMUState: corrupt state (mode %d)", (int)d.mode);
        return fmi3Error;
    }
    for (j = 0; j < ARM_NX; j++) {
        if (!isfinite(d.x[j])) {
            logf_(S, fmi3Error, "fmi3DeserializeFMUState: corrupt state (non-finite x[%d])", j);
            return fmi3Error;
        }
    }
    if (!*FMUState) {
        *FMUState = malloc(sizeof(ArmData));
        if (!*FMUState) {
            logf_(S, fmi3Error, "fmi3DeserializeFMUState: out of memory");
            return fmi3Error;
        }
    }
    memcpy(*FMUState, &d, sizeof(ArmData));
    return fmi3OK;
}

/* ---- Co-Simulation ----------------------------------------------------------------- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    Instance *S = (Instance *)instance;
    if (!S) return fmi3Error;
    if (S->d.mode == MODE_STEP) return fmi3OK; /* no Event Mode: already there */
    logf_(S, fmi3Error, "fmi3EnterStepMode: not initialized");
    return fmi3Error;
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    Instance *S = (Instance *)instance;
    const double h = ARM_INTERNAL_STEP, dt = communicationStepSize;
    double x[ARM_NX], t;
    long long n;
    int j;
    UNUSED(noSetFMUStatePriorToCurrentPoint);
    if (!S) return fmi3Error;
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    t = now(S);
    if (lastSuccessfulTime) *lastSuccessfulTime = t;

    if (S->d.mode != MODE_STEP) {
        logf_(S, fmi3Error, "fmi3DoStep: not in Step Mode (call fmi3ExitInitializationMode first)");
        return fmi3Error;
    }
    if (!(dt > 0.0) || !isfinite(dt)) {
        logf_(S, fmi3Error, "fmi3DoStep: communication step %.15g s must be positive", dt);
        return fmi3Error;
    }
    n = llround(dt / h);
    if (n < 1 || fabs((double)n * h - dt) > 1e-9 * dt) {
        logf_(S, fmi3Error, "fmi3DoStep: communication step %.15g s is not an integer multiple of the "
              "fixed internal step %.15g s", dt, h);
        return fmi3Error;
    }
    if (!isfinite(currentCommunicationPoint) ||
        fabs(currentCommunicationPoint - t) > 1e-9 * fmax(1.0, fabs(t))) {
        logf_(S, fmi3Error, "fmi3DoStep: currentCommunicationPoint %.15g s differs from the FMU time %.15g s",
              currentCommunicationPoint, t);
        return fmi3Error;
    }
    memcpy(x, S->d.x, sizeof(x));
    if (arm_rk4(&S->c, x, S->d.u, h, (long)n)) {
        logf_(S, fmi3Error, "fmi3DoStep: mass matrix D(theta) lost positive definiteness at t = %g s", t);
        return fmi3Error;
    }
    for (j = 0; j < ARM_NX; j++) {
        if (!isfinite(x[j])) {
            logf_(S, fmi3Error, "fmi3DoStep: state became non-finite during [%g, %g] s", t, t + dt);
            return fmi3Error;
        }
    }
    memcpy(S->d.x, x, sizeof(x));
    S->d.nSteps += n;
    if (lastSuccessfulTime) *lastSuccessfulTime = now(S);
    return fmi3OK;
}

/* ---- not provided (capability flags are false in modelDescription.xml) -------------- */

#define NOT_PROVIDED(fname) logf_((Instance *)instance, fmi3Error, #fname ": not provided by this FMU")

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    UNUSED(valueReference); UNUSED(nDependencies);
    NOT_PROVIDED(fmi3GetNumberOfVariableDependencies);
    return fmi3Error;
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[], size_t nDependencies) {
    UNUSED(dependent); UNUSED(elementIndicesOfDependent); UNUSED(independents);
    UNUSED(elementIndicesOfIndependents); UNUSED(dependencyKinds); UNUSED(nDependencies);
    NOT_PROVIDED(fmi3GetVariableDependencies);
    return fmi3Error;
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                        size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns,
                                        const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[],
                                        size_t nSensitivity) {
    UNUSED(unknowns); UNUSED(nUnknowns); UNUSED(knowns); UNUSED(nKnowns); UNUSED(seed); UNUSED(nSeed);
    UNUSED(sensitivity); UNUSED(nSensitivity);
    NOT_PROVIDED(fmi3GetDirectionalDerivative);
    return fmi3Error;
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns,
                                    const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[],
                                    size_t nSensitivity) {
    UNUSED(unknowns); UNUSED(nUnknowns); UNUSED(knowns); UNUSED(nKnowns); UNUSED(seed); UNUSED(nSeed);
    UNUSED(sensitivity); UNUSED(nSensitivity);
    NOT_PROVIDED(fmi3GetAdjointDerivative);
    return fmi3Error;
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    NOT_PROVIDED(fmi3EnterConfigurationMode);
    return fmi3Error;
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    NOT_PROVIDED(fmi3ExitConfigurationMode);
    return fmi3Error;
}

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    UNUSED(valueReferences); UNUSED(nValueReferences); UNUSED(intervals); UNUSED(qualifiers);
    NOT_PROVIDED(fmi3GetIntervalDecimal);
    return fmi3Error;
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    UNUSED(valueReferences); UNUSED(nValueReferences); UNUSED(counters); UNUSED(resolutions);
    UNUSED(qualifiers);
    NOT_PROVIDED(fmi3GetIntervalFraction);
    return fmi3Error;
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    UNUSED(valueReferences); UNUSED(nValueReferences); UNUSED(shifts);
    NOT_PROVIDED(fmi3GetShiftDecimal);
    return fmi3Error;
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    UNUSED(valueReferences); UNUSED(nValueReferences); UNUSED(counters); UNUSED(resolutions);
    NOT_PROVIDED(fmi3GetShiftFraction);
    return fmi3Error;
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    UNUSED(valueReferences); UNUSED(nValueReferences); UNUSED(intervals);
    NOT_PROVIDED(fmi3SetIntervalDecimal);
    return fmi3Error;
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    UNUSED(valueReferences); UNUSED(nValueReferences); UNUSED(counters); UNUSED(resolutions);
    NOT_PROVIDED(fmi3SetIntervalFraction);
    return fmi3Error;
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    UNUSED(valueReferences); UNUSED(nValueReferences); UNUSED(shifts);
    NOT_PROVIDED(fmi3SetShiftDecimal);
    return fmi3Error;
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    UNUSED(valueReferences); UNUSED(nValueReferences); UNUSED(counters); UNUSED(resolutions);
    NOT_PROVIDED(fmi3SetShiftFraction);
    return fmi3Error;
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    NOT_PROVIDED(fmi3EvaluateDiscreteStates);
    return fmi3Error;
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime) {
    UNUSED(discreteStatesNeedUpdate); UNUSED(terminateSimulation); UNUSED(nominalsOfContinuousStatesChanged);
    UNUSED(valuesOfContinuousStatesChanged); UNUSED(nextEventTimeDefined); UNUSED(nextEventTime);
    NOT_PROVIDED(fmi3UpdateDiscreteStates);
    return fmi3Error;
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    NOT_PROVIDED(fmi3EnterContinuousTimeMode);
    return fmi3Error;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    UNUSED(noSetFMUStatePriorToCurrentPoint); UNUSED(enterEventMode); UNUSED(terminateSimulation);
    NOT_PROVIDED(fmi3CompletedIntegratorStep);
    return fmi3Error;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    UNUSED(time);
    NOT_PROVIDED(fmi3SetTime);
    return fmi3Error;
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    UNUSED(continuousStates); UNUSED(nContinuousStates);
    NOT_PROVIDED(fmi3SetContinuousStates);
    return fmi3Error;
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    UNUSED(derivatives); UNUSED(nContinuousStates);
    NOT_PROVIDED(fmi3GetContinuousStateDerivatives);
    return fmi3Error;
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
                                  size_t nEventIndicators) {
    UNUSED(eventIndicators); UNUSED(nEventIndicators);
    NOT_PROVIDED(fmi3GetEventIndicators);
    return fmi3Error;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    UNUSED(continuousStates); UNUSED(nContinuousStates);
    NOT_PROVIDED(fmi3GetContinuousStates);
    return fmi3Error;
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    UNUSED(nominals); UNUSED(nContinuousStates);
    NOT_PROVIDED(fmi3GetNominalsOfContinuousStates);
    return fmi3Error;
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    UNUSED(nEventIndicators);
    NOT_PROVIDED(fmi3GetNumberOfEventIndicators);
    return fmi3Error;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    UNUSED(nContinuousStates);
    NOT_PROVIDED(fmi3GetNumberOfContinuousStates);
    return fmi3Error;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    UNUSED(valueReferences); UNUSED(nValueReferences); UNUSED(orders); UNUSED(values); UNUSED(nValues);
    NOT_PROVIDED(fmi3GetOutputDerivatives);
    return fmi3Error;
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    UNUSED(clockReference); UNUSED(activationTime);
    NOT_PROVIDED(fmi3ActivateModelPartition);
    return fmi3Error;
}
