/* fmi2Error for the plant FMU: a thin FMI 2.0 co-simulation library in front of
 * pythonfmu's (binaries/linux64/<modelIdentifier>.so is this file; pythonfmu's
 * library sits beside it as INNER_NAME and is loaded with dlopen relative to this
 * library's own path).
 *
 * pythonfmu 0.7.0 answers a Python failure only with fmi2Discard (doStep returns
 * false) or fmi2Fatal (an exception, after which it releases the instance's Python
 * objects twice). The model (platform_plant.py) therefore never raises; it logs the
 * failure and sets a hidden Integer (value reference STATUS_VR) to 3. After each
 * call that can fail this wrapper reads it and answers fmi2Error. From then on the
 * instance is in the FMI 2.0 "error" state: getters (for diagnosis),
 * fmi2SetDebugLogging, fmi2Reset and fmi2FreeInstance are forwarded, every other
 * call is refused with fmi2Error and one log line, never passed on. fmi2Reset
 * forwards (pythonfmu makes a fresh Python instance) and leaves the error state.
 *
 * Built by hvsc/fmu/export.py: cc -shared -fPIC -O2 -DSTATUS_VR=<vr> -DINNER_NAME=...
 * Plain C99 and POSIX dlfcn; no Python headers.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <pthread.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifndef STATUS_VR
#error "STATUS_VR (value reference of the model's status Integer) must be defined"
#endif
#ifndef INNER_NAME
#error "INNER_NAME (file name of pythonfmu's library beside this one) must be defined"
#endif

#define EXPORT __attribute__((visibility("default")))

/* FMI 2.0 types (fmi2TypesPlatform.h, fmi2FunctionTypes.h) */
typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef void *fmi2FMUstate;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Integer;
typedef int fmi2Boolean;
typedef char fmi2Char;
typedef const fmi2Char *fmi2String;
typedef char fmi2Byte;
typedef enum { fmi2OK, fmi2Warning, fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending } fmi2Status;
typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;
typedef int fmi2StatusKind;
typedef void (*fmi2CallbackLogger)(fmi2ComponentEnvironment, fmi2String, fmi2Status, fmi2String,
                                   fmi2String, ...);
typedef struct {
    fmi2CallbackLogger logger;
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(fmi2ComponentEnvironment, fmi2Status);
    fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

/* One instance: pythonfmu's component, the importer's callbacks, and the error state. */
typedef struct {
    fmi2Component inner;
    fmi2CallbackFunctions cb;
    char *name;
    int error; /* 1: the FMI 2.0 "error" state (until fmi2Reset) */
} Wrapper;

static void *lib;                /* pythonfmu's library, loaded once per load of this one */
static pthread_mutex_t lib_lock = PTHREAD_MUTEX_INITIALIZER;
static char lib_problem[1200];  /* why it could not be loaded */

/* pythonfmu 0.7.0 keeps its Python state in a static std::shared_ptr and also
 * resets that pointer from the library's __attribute__((destructor)),
 * finalizePythonInterpreter. At process exit glibc runs the static destructors
 * (atexit handlers) before the libraries' destructors (_dl_fini), so the reset
 * then writes to the freed state: the importer aborts at exit now and then
 * ("corrupted double-linked list" in libgfortran's exit handler or elsewhere;
 * valgrind: an invalid read in finalizePythonInterpreter of a block freed by
 * __run_exit_handlers). The fix is to reset it first ourselves: an atexit
 * handler registered after pythonfmu's library is loaded runs before its static
 * destructors, which then find an empty pointer. The state's destructor only
 * wakes and joins pythonfmu's helper thread (and finalizes Python if that
 * thread had started it), so doing it earlier changes nothing else. */
static void (*release_python_state_fn)(void);

static void release_python_state(void) {
    void (*release)(void) = release_python_state_fn;
    release_python_state_fn = NULL;
    if (release)
        release();
}

static void order_python_state_release(void) {
    release_python_state_fn = (void (*)(void))dlsym(lib, "finalizePythonInterpreter");
    if (release_python_state_fn)
        atexit(release_python_state);
}

static void *inner_fn(const char *name) {
    pthread_mutex_lock(&lib_lock);
    if (!lib) {
        Dl_info info;
        char path[1024];
        if (!dladdr((void *)&inner_fn, &info) || !info.dli_fname) {
            snprintf(lib_problem, sizeof lib_problem, "cannot find the FMU's own library path");
        } else {
            const char *slash = strrchr(info.dli_fname, '/');
            int dir = slash ? (int)(slash - info.dli_fname) : 1;
            snprintf(path, sizeof path, "%.*s/%s", dir, slash ? info.dli_fname : ".", INNER_NAME);
            lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
            if (!lib)
                snprintf(lib_problem, sizeof lib_problem, "cannot load %s: %s", path, dlerror());
            else
                order_python_state_release();
        }
    }
    pthread_mutex_unlock(&lib_lock);
    return lib ? dlsym(lib, name) : NULL;
}

__attribute__((destructor)) static void unload(void) {
    release_python_state(); /* before dlclose may unmap it (and its own destructor) */
    if (lib)
        dlclose(lib);
}

static void say(const Wrapper *w, fmi2Status s, const char *fmt, ...) {
    char msg[1400];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    if (w && w->cb.logger)
        w->cb.logger(w->cb.componentEnvironment, w->name, s, "logStatusError", "%s", msg);
}

/* fmi2Error when the model recorded a failure (its status Integer is 3), else `s`. */
static fmi2Status verdict(Wrapper *w, fmi2Status s) {
    typedef fmi2Status (*GetInt)(fmi2Component, const fmi2ValueReference[], size_t, fmi2Integer[]);
    GetInt get = (GetInt)inner_fn("fmi2GetInteger");
    const fmi2ValueReference vr = STATUS_VR;
    fmi2Integer status = 0;
    if (s >= fmi2Fatal)
        return s;
    if (get && get(w->inner, &vr, 1, &status) == fmi2OK && status == fmi2Error)
        s = fmi2Error;
    if (s == fmi2Error)
        w->error = 1;
    return s;
}

#define W ((Wrapper *)c)
#define FN(name, ...) \
    typedef fmi2Status (*name##_t)(fmi2Component, ##__VA_ARGS__); \
    name##_t f = (name##_t)inner_fn(#name); \
    if (!c) return fmi2Error; \
    if (!f) { say(W, fmi2Error, "hvsc plant FMU: %s", lib_problem[0] ? lib_problem : #name " missing"); return fmi2Error; }
/* In the error state, refuse the call without passing it on. */
#define REFUSE_IN_ERROR(name) \
    if (W->error) { \
        say(W, fmi2Error, "hvsc plant FMU: " #name " refused: the instance is in the error " \
            "state after an earlier fmi2Error (call fmi2Reset or fmi2FreeInstance)"); \
        return fmi2Error; \
    }

EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }
EXPORT const char *fmi2GetVersion(void) { return "2.0"; }

EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String guid,
                                     fmi2String resources, const fmi2CallbackFunctions *functions,
                                     fmi2Boolean visible, fmi2Boolean loggingOn) {
    typedef fmi2Component (*Inst)(fmi2String, fmi2Type, fmi2String, fmi2String,
                                  const fmi2CallbackFunctions *, fmi2Boolean, fmi2Boolean);
    Inst f = (Inst)inner_fn("fmi2Instantiate");
    Wrapper *w = calloc(1, sizeof *w);
    if (!w)
        return NULL;
    if (functions)
        w->cb = *functions;
    w->name = strdup(instanceName ? instanceName : "");
    if (!f) {
        say(w, fmi2Fatal, "hvsc plant FMU: %s", lib_problem);
        free(w->name);
        free(w);
        return NULL;
    }
    /* pythonfmu keeps the pointer it is given: hand it our copy, which lives as long */
    w->inner = f(instanceName, fmuType, guid, resources, &w->cb, visible, loggingOn);
    if (!w->inner) {
        free(w->name);
        free(w);
        return NULL;
    }
    return w;
}

EXPORT void fmi2FreeInstance(fmi2Component c) {
    typedef void (*Free)(fmi2Component);
    Free f = (Free)inner_fn("fmi2FreeInstance");
    if (!c)
        return;
    if (f)
        f(W->inner);
    free(W->name);
    free(W);
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n,
                                      const fmi2String cat[]) {
    FN(fmi2SetDebugLogging, fmi2Boolean, size_t, const fmi2String[])
    return f(W->inner, on, n, cat);
}

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDefined, fmi2Real tol,
                                      fmi2Real start, fmi2Boolean stopDefined, fmi2Real stop) {
    FN(fmi2SetupExperiment, fmi2Boolean, fmi2Real, fmi2Real, fmi2Boolean, fmi2Real)
    REFUSE_IN_ERROR(fmi2SetupExperiment)
    return verdict(W, f(W->inner, tolDefined, tol, start, stopDefined, stop));
}

EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    FN(fmi2EnterInitializationMode)
    REFUSE_IN_ERROR(fmi2EnterInitializationMode)
    return verdict(W, f(W->inner));
}

EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    FN(fmi2ExitInitializationMode)
    REFUSE_IN_ERROR(fmi2ExitInitializationMode)
    return verdict(W, f(W->inner));
}

EXPORT fmi2Status fmi2Terminate(fmi2Component c) {
    FN(fmi2Terminate)
    REFUSE_IN_ERROR(fmi2Terminate)
    return verdict(W, f(W->inner));
}

EXPORT fmi2Status fmi2Reset(fmi2Component c) {
    FN(fmi2Reset)
    fmi2Status s = f(W->inner); /* a fresh Python instance: status 0 again */
    W->error = 0;
    return verdict(W, s);
}

#define GETTER(name, T) \
    EXPORT fmi2Status name(fmi2Component c, const fmi2ValueReference vr[], size_t n, T v[]) { \
        FN(name, const fmi2ValueReference[], size_t, T[]) \
        fmi2Status s = f(W->inner, vr, n, v); \
        return s >= fmi2Error ? (W->error = 1, fmi2Error) : s; \
    }
GETTER(fmi2GetReal, fmi2Real)
GETTER(fmi2GetInteger, fmi2Integer)
GETTER(fmi2GetBoolean, fmi2Boolean)
GETTER(fmi2GetString, fmi2String)

#define SETTER(name, T) \
    EXPORT fmi2Status name(fmi2Component c, const fmi2ValueReference vr[], size_t n, \
                           const T v[]) { \
        FN(name, const fmi2ValueReference[], size_t, const T[]) \
        REFUSE_IN_ERROR(name) \
        return verdict(W, f(W->inner, vr, n, v)); \
    }
SETTER(fmi2SetReal, fmi2Real)
SETTER(fmi2SetInteger, fmi2Integer)
SETTER(fmi2SetBoolean, fmi2Boolean)
SETTER(fmi2SetString, fmi2String)

EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    FN(fmi2DoStep, fmi2Real, fmi2Real, fmi2Boolean)
    REFUSE_IN_ERROR(fmi2DoStep)
    return verdict(W, f(W->inner, t, h, noSetPrior));
}

/* The rest are forwarded (pythonfmu answers most with fmi2Error: not supported). */
EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) {
    FN(fmi2GetFMUstate, fmi2FMUstate *)
    return f(W->inner, s);
}
EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) {
    FN(fmi2SetFMUstate, fmi2FMUstate)
    return f(W->inner, s);
}
EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) {
    FN(fmi2FreeFMUstate, fmi2FMUstate *)
    return f(W->inner, s);
}
EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) {
    FN(fmi2SerializedFMUstateSize, fmi2FMUstate, size_t *)
    return f(W->inner, s, n);
}
EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    FN(fmi2SerializeFMUstate, fmi2FMUstate, fmi2Byte[], size_t)
    return f(W->inner, s, b, n);
}
EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n,
                                          fmi2FMUstate *s) {
    FN(fmi2DeSerializeFMUstate, const fmi2Byte[], size_t, fmi2FMUstate *)
    return f(W->inner, b, n, s);
}
EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[],
                                               size_t nu, const fmi2ValueReference z[], size_t nz,
                                               const fmi2Real dv[], fmi2Real dz[]) {
    FN(fmi2GetDirectionalDerivative, const fmi2ValueReference[], size_t,
       const fmi2ValueReference[], size_t, const fmi2Real[], fmi2Real[])
    return f(W->inner, u, nu, z, nz, dv, dz);
}
EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                              size_t n, const fmi2Integer o[], const fmi2Real v[]) {
    FN(fmi2SetRealInputDerivatives, const fmi2ValueReference[], size_t, const fmi2Integer[],
       const fmi2Real[])
    REFUSE_IN_ERROR(fmi2SetRealInputDerivatives)
    return f(W->inner, vr, n, o, v);
}
EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                               size_t n, const fmi2Integer o[], fmi2Real v[]) {
    FN(fmi2GetRealOutputDerivatives, const fmi2ValueReference[], size_t, const fmi2Integer[],
       fmi2Real[])
    return f(W->inner, vr, n, o, v);
}
EXPORT fmi2Status fmi2CancelStep(fmi2Component c) {
    FN(fmi2CancelStep)
    return f(W->inner);
}
EXPORT fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) {
    FN(fmi2GetStatus, const fmi2StatusKind, fmi2Status *)
    return f(W->inner, k, v);
}
EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    FN(fmi2GetRealStatus, const fmi2StatusKind, fmi2Real *)
    return f(W->inner, k, v);
}
EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) {
    FN(fmi2GetIntegerStatus, const fmi2StatusKind, fmi2Integer *)
    return f(W->inner, k, v);
}
EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) {
    FN(fmi2GetBooleanStatus, const fmi2StatusKind, fmi2Boolean *)
    return f(W->inner, k, v);
}
EXPORT fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) {
    FN(fmi2GetStringStatus, const fmi2StatusKind, fmi2String *)
    return f(W->inner, k, v);
}
