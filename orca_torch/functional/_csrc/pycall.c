/*
 * Python's C-API entry points to the kernels of orca_kernel.c that small calls reach, for
 * _native.py: about 1.3 us less a call than ctypes (its argument conversions) on the machine
 * of benchmarks/results/call_overhead.json, where a single rollout's whole hard forward
 * took ~9 us. This file is the only one that includes Python.h; it is built after the kernel
 * library, and where it cannot be built (no Python headers), the same kernels are called
 * through ctypes.
 *
 * The module holds no kernel code: init() receives the addresses of the kernel library's
 * functions (as ctypes loaded them), so both ways call the same machine code. Each wrapper
 * takes the positional arguments of its kernel in the kernel's order (a pointer: an int
 * address or None; an integer: an int, bool or anything with __index__; a real: any
 * number, rounded to float for the float32 kernels, as ctypes rounds), releases the GIL
 * around the kernel, as ctypes does, and returns the kernel's int return code. Unlike
 * ctypes, an integer out of its C type's range is an OverflowError, not truncated.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>

typedef int (*hard_one_f32_t)(const float *, int64_t, int64_t, float, float *, int);
typedef int (*hard_one_f64_t)(const double *, int64_t, int64_t, double, double *, int);
typedef int (*hard_fwd_f32_t)(const float *, int64_t, int64_t, int64_t, const int64_t *,
                              const int64_t *, float, float *, void *, int64_t, int, int);
typedef int (*hard_fwd_f64_t)(const double *, int64_t, int64_t, int64_t, const int64_t *,
                              const int64_t *, double, double *, void *, int64_t, int, int);
typedef int (*hard_bwd_f32_t)(const float *, int64_t, int64_t, int64_t, const int64_t *,
                              const int64_t *, float, const void *, int64_t, float *, int);
typedef int (*hard_bwd_f64_t)(const double *, int64_t, int64_t, int64_t, const int64_t *,
                              const int64_t *, double, const void *, int64_t, double *, int);
typedef int (*smooth_one_f32_t)(const float *, int64_t, int64_t, float, float, float *, int);
typedef int (*smooth_one_f64_t)(const double *, int64_t, int64_t, double, double, double *,
                                int);

/* the kernels, in init()'s order (NULL until init) */
static hard_one_f32_t k_hard_one_f32;
static hard_one_f64_t k_hard_one_f64;
static hard_fwd_f32_t k_hard_fwd_f32;
static hard_fwd_f64_t k_hard_fwd_f64;
static smooth_one_f32_t k_smooth_one_f32;
static smooth_one_f64_t k_smooth_one_f64;
static hard_bwd_f32_t k_hard_bwd_f32;
static hard_bwd_f64_t k_hard_bwd_f64;
#define N_KERNELS 8

static int arg_ptr(PyObject *o, void **p, int i) {
  if (o == Py_None) {
    *p = NULL;
    return 0;
  }
  if (!PyLong_Check(o)) {
    PyErr_Format(PyExc_TypeError, "argument %d: expected an int address or None, got %.80s",
                 i + 1, Py_TYPE(o)->tp_name);
    return -1;
  }
  *p = PyLong_AsVoidPtr(o);
  return PyErr_Occurred() ? -1 : 0;
}

static int arg_i64(PyObject *o, int64_t *v, int i) {
  long long x;
  if (PyLong_Check(o)) { /* (bool is an int) */
    x = PyLong_AsLongLong(o);
  } else { /* numpy integers, 0-dim integer tensors, ... */
    PyObject *idx = PyNumber_Index(o);
    if (!idx) {
      PyErr_Clear();
      PyErr_Format(PyExc_TypeError, "argument %d: expected an int, got %.80s", i + 1,
                   Py_TYPE(o)->tp_name);
      return -1;
    }
    x = PyLong_AsLongLong(idx);
    Py_DECREF(idx);
  }
  if (x == -1 && PyErr_Occurred()) return -1;
  *v = (int64_t)x;
  return 0;
}

static int arg_int(PyObject *o, int *v, int i) {
  int64_t x;
  if (arg_i64(o, &x, i)) return -1;
  if (x < INT32_MIN || x > INT32_MAX) {
    PyErr_Format(PyExc_OverflowError, "argument %d: %lld does not fit a C int", i + 1,
                 (long long)x);
    return -1;
  }
  *v = (int)x;
  return 0;
}

static int arg_real(PyObject *o, double *v, int i) {
  double x = PyFloat_AsDouble(o);
  if (x == -1.0 && PyErr_Occurred()) {
    if (!PyErr_ExceptionMatches(PyExc_TypeError)) return -1; /* e.g. an int beyond double */
    PyErr_Clear();
    PyErr_Format(PyExc_TypeError, "argument %d: expected a number, got %.80s", i + 1,
                 Py_TYPE(o)->tp_name);
    return -1;
  }
  *v = x;
  return 0;
}

static int check_call(Py_ssize_t n, Py_ssize_t want, const void *kernel, const char *name) {
  if (n != want) {
    PyErr_Format(PyExc_TypeError, "%s takes %zd arguments (%zd given)", name, want, n);
    return -1;
  }
  if (!kernel) {
    PyErr_Format(PyExc_RuntimeError, "%s: init() has not been called", name);
    return -1;
  }
  return 0;
}

/* (cost, T, N, scale, out, want_exp) */
#define HARD_ONE(SUF, REAL)                                                                  \
  static PyObject *py_hard_one_##SUF(PyObject *self, PyObject *const *a, Py_ssize_t n) {    \
    (void)self;                                                                              \
    void *cost, *out;                                                                        \
    int64_t T, N;                                                                            \
    double scale;                                                                            \
    int want_exp, rc;                                                                        \
    if (check_call(n, 6, (const void *)k_hard_one_##SUF, "orca_hard_fwd_one_" #SUF) ||      \
        arg_ptr(a[0], &cost, 0) || arg_i64(a[1], &T, 1) || arg_i64(a[2], &N, 2) ||           \
        arg_real(a[3], &scale, 3) || arg_ptr(a[4], &out, 4) || arg_int(a[5], &want_exp, 5)) \
      return NULL;                                                                           \
    Py_BEGIN_ALLOW_THREADS                                                                   \
    rc = k_hard_one_##SUF((const REAL *)cost, T, N, (REAL)scale, (REAL *)out, want_exp);     \
    Py_END_ALLOW_THREADS                                                                     \
    return PyLong_FromLong(rc);                                                              \
  }

/* (cost, M, T, N, nlen, tlen, scale, out, choices, lane_end, want_exp, n_threads) */
#define HARD_FWD(SUF, REAL)                                                                  \
  static PyObject *py_hard_fwd_##SUF(PyObject *self, PyObject *const *a, Py_ssize_t n) {    \
    (void)self;                                                                              \
    void *cost, *nlen, *tlen, *out, *choices;                                                \
    int64_t M, T, N, lane_end;                                                               \
    double scale;                                                                            \
    int want_exp, n_threads, rc;                                                             \
    if (check_call(n, 12, (const void *)k_hard_fwd_##SUF, "orca_hard_fwd_" #SUF) ||         \
        arg_ptr(a[0], &cost, 0) || arg_i64(a[1], &M, 1) || arg_i64(a[2], &T, 2) ||           \
        arg_i64(a[3], &N, 3) || arg_ptr(a[4], &nlen, 4) || arg_ptr(a[5], &tlen, 5) ||        \
        arg_real(a[6], &scale, 6) || arg_ptr(a[7], &out, 7) || arg_ptr(a[8], &choices, 8) || \
        arg_i64(a[9], &lane_end, 9) || arg_int(a[10], &want_exp, 10) ||                      \
        arg_int(a[11], &n_threads, 11))                                                      \
      return NULL;                                                                           \
    Py_BEGIN_ALLOW_THREADS                                                                   \
    rc = k_hard_fwd_##SUF((const REAL *)cost, M, T, N, (const int64_t *)nlen,                \
                          (const int64_t *)tlen, (REAL)scale, (REAL *)out, choices, lane_end, \
                          want_exp, n_threads);                                              \
    Py_END_ALLOW_THREADS                                                                     \
    return PyLong_FromLong(rc);                                                              \
  }

/* (gin, M, T, N, nlen, tlen, scale, choices, lane_end, grad, n_threads) */
#define HARD_BWD(SUF, REAL)                                                                  \
  static PyObject *py_hard_bwd_##SUF(PyObject *self, PyObject *const *a, Py_ssize_t n) {    \
    (void)self;                                                                              \
    void *gin, *nlen, *tlen, *choices, *grad;                                                \
    int64_t M, T, N, lane_end;                                                               \
    double scale;                                                                            \
    int n_threads, rc;                                                                       \
    if (check_call(n, 11, (const void *)k_hard_bwd_##SUF, "orca_hard_bwd_" #SUF) ||         \
        arg_ptr(a[0], &gin, 0) || arg_i64(a[1], &M, 1) || arg_i64(a[2], &T, 2) ||            \
        arg_i64(a[3], &N, 3) || arg_ptr(a[4], &nlen, 4) || arg_ptr(a[5], &tlen, 5) ||        \
        arg_real(a[6], &scale, 6) || arg_ptr(a[7], &choices, 7) ||                           \
        arg_i64(a[8], &lane_end, 8) || arg_ptr(a[9], &grad, 9) ||                            \
        arg_int(a[10], &n_threads, 10))                                                      \
      return NULL;                                                                           \
    Py_BEGIN_ALLOW_THREADS                                                                   \
    rc = k_hard_bwd_##SUF((const REAL *)gin, M, T, N, (const int64_t *)nlen,                 \
                          (const int64_t *)tlen, (REAL)scale, choices, lane_end, (REAL *)grad, \
                          n_threads);                                                        \
    Py_END_ALLOW_THREADS                                                                     \
    return PyLong_FromLong(rc);                                                              \
  }

/* (cost, T, N, tau, gamma, out, want_exp) */
#define SMOOTH_ONE(SUF, REAL)                                                                \
  static PyObject *py_smooth_one_##SUF(PyObject *self, PyObject *const *a, Py_ssize_t n) {  \
    (void)self;                                                                              \
    void *cost, *out;                                                                        \
    int64_t T, N;                                                                            \
    double tau, gamma;                                                                       \
    int want_exp, rc;                                                                        \
    if (check_call(n, 7, (const void *)k_smooth_one_##SUF,                                   \
                   "orca_smooth_fwd_one_" #SUF "_small") ||                                  \
        arg_ptr(a[0], &cost, 0) || arg_i64(a[1], &T, 1) || arg_i64(a[2], &N, 2) ||           \
        arg_real(a[3], &tau, 3) || arg_real(a[4], &gamma, 4) || arg_ptr(a[5], &out, 5) ||    \
        arg_int(a[6], &want_exp, 6))                                                         \
      return NULL;                                                                           \
    Py_BEGIN_ALLOW_THREADS                                                                   \
    rc = k_smooth_one_##SUF((const REAL *)cost, T, N, (REAL)tau, (REAL)gamma, (REAL *)out,   \
                            want_exp);                                                       \
    Py_END_ALLOW_THREADS                                                                     \
    return PyLong_FromLong(rc);                                                              \
  }

HARD_ONE(f32, float)
HARD_ONE(f64, double)
HARD_FWD(f32, float)
HARD_FWD(f64, double)
SMOOTH_ONE(f32, float)
SMOOTH_ONE(f64, double)
HARD_BWD(f32, float)
HARD_BWD(f64, double)

/* init((addresses of orca_hard_fwd_one_f32, _f64, orca_hard_fwd_f32, _f64,
 *       orca_smooth_fwd_one_f32_small, _f64_small, orca_hard_bwd_f32, _f64)) */
static PyObject *py_init(PyObject *self, PyObject *arg) {
  (void)self;
  if (!PyTuple_Check(arg) || PyTuple_GET_SIZE(arg) != N_KERNELS) {
    PyErr_Format(PyExc_TypeError, "init expects a tuple of %d addresses", N_KERNELS);
    return NULL;
  }
  void *p[N_KERNELS];
  for (int i = 0; i < N_KERNELS; ++i) {
    if (arg_ptr(PyTuple_GET_ITEM(arg, i), &p[i], i)) return NULL;
    if (!p[i]) {
      PyErr_Format(PyExc_ValueError, "init: address %d is NULL", i + 1);
      return NULL;
    }
  }
  k_hard_one_f32 = (hard_one_f32_t)p[0];
  k_hard_one_f64 = (hard_one_f64_t)p[1];
  k_hard_fwd_f32 = (hard_fwd_f32_t)p[2];
  k_hard_fwd_f64 = (hard_fwd_f64_t)p[3];
  k_smooth_one_f32 = (smooth_one_f32_t)p[4];
  k_smooth_one_f64 = (smooth_one_f64_t)p[5];
  k_hard_bwd_f32 = (hard_bwd_f32_t)p[6];
  k_hard_bwd_f64 = (hard_bwd_f64_t)p[7];
  Py_RETURN_NONE;
}

#define FAST(name, fn) {name, (PyCFunction)(void (*)(void))fn, METH_FASTCALL, NULL}
static PyMethodDef methods[] = {
    {"init", py_init, METH_O, "init(addresses): the kernels' addresses, in the file's order"},
    FAST("orca_hard_fwd_one_f32", py_hard_one_f32),
    FAST("orca_hard_fwd_one_f64", py_hard_one_f64),
    FAST("orca_hard_fwd_f32", py_hard_fwd_f32),
    FAST("orca_hard_fwd_f64", py_hard_fwd_f64),
    FAST("orca_smooth_fwd_one_f32_small", py_smooth_one_f32),
    FAST("orca_smooth_fwd_one_f64_small", py_smooth_one_f64),
    FAST("orca_hard_bwd_f32", py_hard_bwd_f32),
    FAST("orca_hard_bwd_f64", py_hard_bwd_f64),
    {NULL, NULL, 0, NULL},
};
#undef FAST

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_orca_pycall",
    "C-API entry points to orca_torch's kernels (see orca_torch/functional/_native.py)", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__orca_pycall(void) { return PyModule_Create(&module); }
