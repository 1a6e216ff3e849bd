/* A joint-space PID position loop per cylinder as an FMI 2.0 co-simulation
 * FMU, written independently of hvsc's Python/numba PID: the suite compiles
 * it (fmpy + cmake) and runs it in the loop with hvsc run --controller fmu:.
 *
 * Desired leg lengths by inverse kinematics of the reference angles
 * (R = Rz(phi) Ry(theta) Rx(psi)), error = desired stroke - measured
 * position; integral clamped to +-ilim/ki; derivative of the error,
 * first-order filtered (coefficient a); command clipped to [-1, 1]; 0 for a
 * drive that is not healthy; fmi2DoStep fails from t = fail_after_s on
 * when that parameter is positive. Start values come from params.h, which the
 * test writes together with modelDescription.xml.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "params.h"

typedef struct {
    double v[N_VARS];
    double integ[4], prev[4], deriv[4];
    int first;
    const fmi2CallbackFunctions *cb;
    fmi2String name;
} Instance;

static void set_defaults(Instance *c) {
    static const double start[N_VARS] = START_VALUES;
    memcpy(c->v, start, sizeof start);
    memset(c->integ, 0, sizeof c->integ);
    memset(c->prev, 0, sizeof c->prev);
    memset(c->deriv, 0, sizeof c->deriv);
    c->first = 1;
}

static double clip(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

static void control(Instance *c) {
    const double *v = c->v;
    double cps = cos(v[VR_REF + 0]), sps = sin(v[VR_REF + 0]);
    double cth = cos(v[VR_REF + 1]), sth = sin(v[VR_REF + 1]);
    double cph = cos(v[VR_REF + 2]), sph = sin(v[VR_REF + 2]);
    double r[3][3] = {
        {cph * cth, cph * sth * sps - sph * cps, cph * sth * cps + sph * sps},
        {sph * cth, sph * sth * sps + cph * cps, sph * sth * cps - cph * sps},
        {-sth, cth * sps, cth * cps},
    };
    double kp = v[VR_KP], ki = v[VR_KI], kd = v[VR_KD], ilim = v[VR_ILIM];
    double a = v[VR_A], period = v[VR_PERIOD];
    for (int i = 0; i < 4; i++) {
        const double *p = &v[VR_PLAT + 3 * i], *b = &v[VR_BASE + 3 * i];
        double d[3];
        for (int k = 0; k < 3; k++)
            d[k] = r[k][0] * p[0] + r[k][1] * p[1] + r[k][2] * p[2] - b[k];
        double length = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        double err = (length - v[VR_LHOME + i]) - v[VR_X + i];
        if (v[VR_HEALTH + i] <= 0.0) {
            c->v[VR_U + i] = 0.0;
            continue;
        }
        if (ki > 0.0)
            c->integ[i] = clip(c->integ[i] + err * period, -ilim / ki, ilim / ki);
        double de = c->first ? 0.0 : (err - c->prev[i]) / period;
        c->deriv[i] = a * c->deriv[i] + (1.0 - a) * de;
        c->prev[i] = err;
        c->v[VR_U + i] = clip(kp * err + ki * c->integ[i] + kd * c->deriv[i], -1.0, 1.0);
    }
    c->first = 0;
}

/* ---- FMI 2.0 API ---- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    (void)c; (void)on; (void)n; (void)cat;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible,
                              fmi2Boolean logging) {
    (void)res; (void)visible; (void)logging;
    if (type != fmi2CoSimulation || !guid || strcmp(guid, GUID) != 0) return NULL;
    Instance *c = calloc(1, sizeof(Instance));
    if (!c) return NULL;
    c->cb = cb;
    c->name = name;
    set_defaults(c);
    return c;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real t0,
                               fmi2Boolean stopDef, fmi2Real t1) {
    (void)c; (void)tolDef; (void)tol; (void)t0; (void)stopDef; (void)t1;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2Reset(fmi2Component c) {
    set_defaults((Instance *)c);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    Instance *s = c;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= N_VARS) return fmi2Error;
        v[i] = s->v[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                       const fmi2Real v[]) {
    Instance *s = c;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= N_VARS || (vr[i] >= VR_U && vr[i] < VR_U + 4)) return fmi2Error;
        s->v[vr[i]] = v[i];
    }
    return fmi2OK;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean discard) {
    (void)t; (void)discard;
    Instance *s = c;
    if (!(h > 0.0)) return fmi2Error;
    if (isnan(s->v[VR_X])) return fmi2Error; /* a NaN reading: refuse the step */
    /* a step that fails on purpose (parameter fail_after_s > 0), for the tests */
    if (s->v[VR_FAIL] > 0.0 && t >= s->v[VR_FAIL]) return fmi2Error;
    control(s);
    return fmi2OK;
}

#define UNSUPPORTED(...) { return fmi2Error; }
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) UNSUPPORTED()
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) UNSUPPORTED()
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) UNSUPPORTED()
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) UNSUPPORTED()
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) UNSUPPORTED()
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) UNSUPPORTED()
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) UNSUPPORTED()
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) UNSUPPORTED()
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) UNSUPPORTED()
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) UNSUPPORTED()
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) UNSUPPORTED()
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) UNSUPPORTED()
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
    const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[]) UNSUPPORTED()
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
    const fmi2Integer order[], const fmi2Real v[]) UNSUPPORTED()
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
    const fmi2Integer order[], fmi2Real v[]) UNSUPPORTED()
fmi2Status fmi2CancelStep(fmi2Component c) UNSUPPORTED()
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) UNSUPPORTED()
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) UNSUPPORTED()
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) UNSUPPORTED()
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) UNSUPPORTED()
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) UNSUPPORTED()
