/*
 * Shared by the C kernels of orca_torch: a thread launcher, argument checks and branch-free
 * exp / log1p that the compiler can vectorise.
 *
 * Return codes of every exported function: 0 ok, 1 a NaN/inf in the valid costs (the
 * result is meaningless), 2 a scratch allocation failed, 3 an argument (a length, a size)
 * is out of range: nothing was read or written; 4 (the one-rollout kernels that keep what a
 * backward needs) this case is the lane kernels': nothing was written, call those.
 *
 * The library is compiled with -ffp-contract=off: a multiply followed by an add must stay
 * two roundings, as in torch, or the hard kernels would not be exact.
 */
#ifndef ORCA_COMMON_H
#define ORCA_COMMON_H

#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define ORCA_OK 0
#define ORCA_NONFINITE 1
#define ORCA_NOMEM 2
#define ORCA_BADARG 3
#define ORCA_FALLBACK 4

/* Runs fn on jobs[0..n) (each job_size bytes): job 0 on the calling thread, the others on
 * threads of their own (or here, should a thread fail to start). */
typedef void *(*worker_fn)(void *);
#define MAX_THREADS 64
static inline void run_threads(worker_fn fn, void *jobs, size_t job_size, int n) {
  pthread_t threads[MAX_THREADS];
  int started[MAX_THREADS] = {0};
  for (int k = 1; k < n; ++k)
    started[k] = pthread_create(&threads[k], NULL, fn, (char *)jobs + k * job_size) == 0;
  fn(jobs);
  for (int k = 1; k < n; ++k) {
    if (started[k]) pthread_join(threads[k], NULL);
    else fn((char *)jobs + k * job_size);
  }
}

/* Work sharing: threads take the next unit (a lane block, a problem) from a shared counter,
 * so that on a busy machine a thread that gets descheduled just takes fewer units instead
 * of holding back a fixed half of the work. */
static inline int64_t take_next(int64_t *next) {
  return __atomic_fetch_add(next, 1, __ATOMIC_RELAXED);
}

static inline int clamp_threads(int n_threads, int64_t units) {
  if (n_threads > units) n_threads = (int)(units > 0 ? units : 1);
  if (n_threads < 1) n_threads = 1;
  if (n_threads > MAX_THREADS) n_threads = MAX_THREADS;
  return n_threads;
}

/* Sizes must be positive (M may be 0) and lengths in [1, max]: kernels index with them. */
static inline int sizes_ok(int64_t M, int64_t T, int64_t N) {
  return M >= 0 && T >= 1 && N >= 1 && T <= (INT64_MAX / N) && M <= INT64_MAX / (T * N);
}
static inline int lengths_ok(const int64_t *len, int64_t count, int64_t max) {
  if (!len) return 1;
  for (int64_t i = 0; i < count; ++i)
    if (len[i] < 1 || len[i] > max) return 0;
  return 1;
}

/* ------------------------------------------------------------------------------------
 * exp(x) and log1p(y) without branches (selects only), so that loops over lanes vectorise.
 * exp: x = k ln2 + r with |r| <= ln2 / 2, e^r by its Taylor series (degree 7 in float, 13
 * in double: truncation under 3e-8 and 5e-18 relative), 2^k from the exponent bits.
 * Arguments below the smallest normal result give 0, above the largest give inf.
 * log1p(y) for y in [0, 1]: w = 1 + y rounded, log1p(y) = log(w) + (y - (w - 1)) / w (the
 * second term, under half an ulp, with 1 / w to 12%); log(w) = e ln2 + 2 atanh(z),
 * z = (m - 1) / (m + 1), m = w / 2^e in [0.707, 1.414] (|z| < 0.172), by its odd series
 * (terms to z^9 in float, z^21 in double). The polynomials are evaluated by Estrin's
 * scheme with fused multiply-adds where the machine has them (short dependency chains:
 * the smooth ORCA recursion is a chain of these calls). Only the smooth kernels and the
 * final exp of the rewards use them; the hard recursion is adds and maxes only.
 * ------------------------------------------------------------------------------------ */
#if defined(__FMA__)
#define MADDF(a, b, c) fmaf((a), (b), (c))
#define MADD(a, b, c) fma((a), (b), (c))
#else
#define MADDF(a, b, c) ((a) * (b) + (c))
#define MADD(a, b, c) ((a) * (b) + (c))
#endif

/* NAN0: a NaN argument gives 0 instead of NaN (the smooth kernels' log-sum-exp of two -inf,
 * whose difference is NaN, is -inf + log1p(0)); with a constant flag the select is the one
 * that underflows to 0 anyway, so both variants cost the same. NEG: the caller guarantees
 * x <= 0 or NaN (the smooth kernels' lo - hi): the upper clamp and its select go, the
 * same values for those arguments in ~3 fewer operations (6-8% of a smooth cell). */
static inline float orca_expf_(float x, const int NAN0, const int NEG) {
  const float lo = -87.3f, hi = 88.0f;
  float xc = x < lo ? lo : ((!NEG && x > hi) ? hi : x);
  const float shifter = 12582912.0f; /* 1.5 * 2^23: adding it rounds to an integer */
  float kf = xc * 1.44269504f + shifter;
  uint32_t kbits; /* unsigned: wrapping arithmetic, defined for every argument (a NaN's
                   * bits give a k whose shift below would overflow a signed int) */
  memcpy(&kbits, &kf, sizeof kbits);
  uint32_t k = kbits - 0x4B400000u;
  kf = kf - shifter;
  float r = MADDF(kf, -0.693145752f, xc); /* ln2 split in two: the high part is exact */
  r = MADDF(kf, -1.42860677e-6f, r);
  float r2 = r * r, r4 = r2 * r2;
  float p01 = r + 1.0f, p23 = MADDF(r, 1.0f / 6.0f, 0.5f);
  float p45 = MADDF(r, 1.0f / 120.0f, 1.0f / 24.0f), p67 = MADDF(r, 1.0f / 5040.0f, 1.0f / 720.0f);
  float p = MADDF(r4, MADDF(r2, p67, p45), MADDF(r2, p23, p01));
  uint32_t sbits = (k + 127u) << 23;
  float s;
  memcpy(&s, &sbits, sizeof s);
  float out = p * s;
  out = (NAN0 ? !(x >= lo) : x < lo) ? 0.0f : out;
  if (!NEG) out = x > hi ? INFINITY : out;
  return out;
}
static inline float orca_expf(float x) { return orca_expf_(x, 0, 0); }
static inline float orca_expf0(float x) { return orca_expf_(x, 1, 0); }
static inline float orca_expf0_neg(float x) { return orca_expf_(x, 1, 1); } /* x <= 0 or NaN */

static inline double orca_exp_(double x, const int NAN0, const int NEG) {
  const double lo = -708.0, hi = 709.0;
  double xc = x < lo ? lo : ((!NEG && x > hi) ? hi : x);
  const double shifter = 6755399441055744.0; /* 1.5 * 2^52 */
  double kf = xc * 1.4426950408889634 + shifter;
  uint64_t kbits; /* unsigned, as in orca_expf_ */
  memcpy(&kbits, &kf, sizeof kbits);
  uint64_t k = kbits - 0x4338000000000000ULL;
  kf = kf - shifter;
  double r = MADD(kf, -0.693147180369123816490, xc); /* high part of ln2: 32 bits */
  r = MADD(kf, -1.90821492927058770002e-10, r);
  double r2 = r * r, r4 = r2 * r2, r8 = r4 * r4;
  double p01 = r + 1.0, p23 = MADD(r, 1.0 / 6.0, 0.5);
  double p45 = MADD(r, 1.0 / 120.0, 1.0 / 24.0), p67 = MADD(r, 1.0 / 5040.0, 1.0 / 720.0);
  double p89 = MADD(r, 1.0 / 362880.0, 1.0 / 40320.0);
  double pab = MADD(r, 1.0 / 39916800.0, 1.0 / 3628800.0);
  double pcd = MADD(r, 1.0 / 6227020800.0, 1.0 / 479001600.0);
  double p03 = MADD(r2, p23, p01), p47 = MADD(r2, p67, p45), p8b = MADD(r2, pab, p89);
  double p07 = MADD(r4, p47, p03), p8d = MADD(r4, pcd, p8b);
  double p = MADD(r8, p8d, p07);
  uint64_t sbits = (k + 1023u) << 52;
  double s;
  memcpy(&s, &sbits, sizeof s);
  double out = p * s;
  out = (NAN0 ? !(x >= lo) : x < lo) ? 0.0 : out;
  if (!NEG) out = x > hi ? INFINITY : out;
  return out;
}
static inline double orca_exp(double x) { return orca_exp_(x, 0, 0); }
static inline double orca_exp0(double x) { return orca_exp_(x, 1, 0); }
static inline double orca_exp0_neg(double x) { return orca_exp_(x, 1, 1); } /* x <= 0 or NaN */

static inline float orca_log1pf(float y) { /* y in [0, 1] (e^d for d <= 0) */
  float w = 1.0f + y;
  float corr = (y - (w - 1.0f)) * MADDF(w, -0.5f, 1.5f);
  int big = w > 1.41421356f;
  float m = big ? w * 0.5f : w;
  float z = (m - 1.0f) / (m + 1.0f), z2 = z * z, z4 = z2 * z2;
  float s01 = MADDF(z2, 1.0f / 3.0f, 1.0f), s23 = MADDF(z2, 1.0f / 7.0f, 1.0f / 5.0f);
  float s = MADDF(z4, MADDF(z4, 1.0f / 9.0f, s23), s01);
  float lg = 2.0f * z * s;
  lg = big ? lg + 0.693147181f : lg;
  return lg + corr;
}

static inline double orca_log1p(double y) { /* y in [0, 1] */
  double w = 1.0 + y;
  double corr = (y - (w - 1.0)) * MADD(w, -0.5, 1.5);
  int big = w > 1.4142135623730951;
  double m = big ? w * 0.5 : w;
  double z = (m - 1.0) / (m + 1.0), z2 = z * z, z4 = z2 * z2, z8 = z4 * z4;
  double s01 = MADD(z2, 1.0 / 3.0, 1.0), s23 = MADD(z2, 1.0 / 7.0, 1.0 / 5.0);
  double s45 = MADD(z2, 1.0 / 11.0, 1.0 / 9.0), s67 = MADD(z2, 1.0 / 15.0, 1.0 / 13.0);
  double s89 = MADD(z2, 1.0 / 19.0, 1.0 / 17.0);
  double s03 = MADD(z4, s23, s01), s47 = MADD(z4, s67, s45), s8a = MADD(z4, 1.0 / 21.0, s89);
  double s = MADD(z8, MADD(z8, s8a, s47), s03);
  double lg = 2.0 * z * s;
  lg = big ? lg + 0.69314718055994530942 : lg;
  return lg + corr;
}

/* log(x) for finite x > 0 (double): x = 2^e m, m in [0.707, 1.414], then the series of
 * log1p's. Vectorisable. */
static inline double orca_log(double x) {
  int64_t bits;
  memcpy(&bits, &x, sizeof bits);
  int64_t e = ((bits >> 52) & 0x7ff) - 1023;
  int64_t mbits = (bits & 0x000fffffffffffffLL) | 0x3ff0000000000000LL;
  double m;
  memcpy(&m, &mbits, sizeof m);
  int big = m > 1.4142135623730951;
  m = big ? m * 0.5 : m;
  double ef = (double)(big ? e + 1 : e);
  double z = (m - 1.0) / (m + 1.0), z2 = z * z, z4 = z2 * z2, z8 = z4 * z4;
  double s01 = MADD(z2, 1.0 / 3.0, 1.0), s23 = MADD(z2, 1.0 / 7.0, 1.0 / 5.0);
  double s45 = MADD(z2, 1.0 / 11.0, 1.0 / 9.0), s67 = MADD(z2, 1.0 / 15.0, 1.0 / 13.0);
  double s89 = MADD(z2, 1.0 / 19.0, 1.0 / 17.0);
  double s03 = MADD(z4, s23, s01), s47 = MADD(z4, s67, s45), s8a = MADD(z4, 1.0 / 21.0, s89);
  double sr = MADD(z8, MADD(z8, s8a, s47), s03);
  return MADD(ef, 0.69314718055994530942, 2.0 * z * sr);
}

/* Sum of a[k] * b[k] (n a multiple of 8) in 8 interleaved partial sums, so that it
 * vectorises without reassociating one sum (no -ffast-math). */
static inline double dot8(const double *a, const double *b, int64_t n) {
  double acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  for (int64_t k = 0; k < n; k += 8)
    for (int l = 0; l < 8; ++l) acc[l] += a[k + l] * b[k + l];
  return ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
}

#endif
