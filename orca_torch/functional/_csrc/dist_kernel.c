/*
 * Pairwise distances between the rows of X (R, F) and the rows of Y (C, F), computed from
 * the differences x_f - y_f: never by |x|^2 + |y|^2 - 2 x.y, which cancels all the digits
 * of a near match (6-23% errors in float32 for F > 64, and exact zeros once one frame is far
 * larger than the rest). The sums only add squares, so their relative error is that of the
 * additions, whatever F and whatever the spread of scales between rows.
 *
 * Forward (euclid_fwd_*), out[r][c] by mode:
 *   DK_SQUARED  sum_f (x_rf - y_cf)^2
 *   DK_ROOT     its square root
 *   DK_COSINE   |u_r - v_c|^2 / 2 = 1 - cos(x_r, y_c) of the unit rows u = x / |x|, v = y / |y|
 *               (X and Y are the rows, scaled by the caller into the safe range; the kernel
 *               normalises them with norms summed in double), clamped to [0, 2]; 1 where a
 *               row is zero.
 * - fast path: Y is packed by blocks of CW = 2 VL columns, Yp[block][f][0..CW); a block of
 *   RB rows of X against CW columns takes, at each f, the two vectors Yp[block][f] against
 *   the broadcast x_if of each row: 2 RB accumulators of VL pairs, no horizontal sums, any F.
 *   float32 sums are kept in float32 over CHUNK steps of f (CHUNK terms per pair: a worst-
 *   case relative error of CHUNK/2 eps, about one eps in practice), then added in double;
 *   float64 sums are double throughout.
 * - exact path, per pair, in double: where the fast path could over- or underflow.
 *   Overflow: a row whose largest |entry| exceeds BIG (2^40 in float32, 2^400 in float64)
 *   could square past the float range. Underflow: squares below the smallest normal number
 *   lose digits, which matters only when the whole sum is tiny: pairs whose fast sum is
 *   below `recheck` are recomputed. float32 rows are differenced and squared in double (no
 *   float32 value squares out of double's range); float64 rows are first scaled by a power
 *   of two (exact) taken from the larger of the two rows' largest entries.
 * - cosine: the float32 unit rows round (eps per entry), which costs about eps / |u - v|
 *   relative: pairs whose fast sum is below `recheck` are recomputed from the rows and
 *   their double inverse norms, which leaves double's rounding only.
 *
 * Backward (euclid_bwd_*): gx[r] = sum_c W[r][c] (x_r - y_c), gy[c] = sum_r W[r][c] (y_c - x_r),
 * also from the differences. The caller sets W from the output's gradient (2 g for squared
 * distances, g / d for distances, g for the cosine of unit rows).
 *
 * The fast loops may contract a * b + c into a fused multiply-add (more accurate, and
 * faster); the exact pair sums may not, so that identical rows give exactly 0.
 */
#include "common.h"

#if defined(__clang__)
#define DK_CONTRACT_BEGIN
#define DK_CONTRACT_END
#define DK_CONTRACT_HERE _Pragma("clang fp contract(fast)")
#elif defined(__GNUC__)
#define DK_CONTRACT_BEGIN _Pragma("GCC push_options") _Pragma("GCC optimize(\"fp-contract=fast\")")
#define DK_CONTRACT_END _Pragma("GCC pop_options")
#define DK_CONTRACT_HERE
#else
#define DK_CONTRACT_BEGIN
#define DK_CONTRACT_END
#define DK_CONTRACT_HERE
#endif

#define DK_SQUARED 0
#define DK_ROOT 1
#define DK_COSINE 2

#define RB 4     /* rows of X per block */
#define CHUNK 32 /* steps along f summed in the input precision before adding in double */

typedef float dk_v8f __attribute__((vector_size(32)));
typedef double dk_v4d __attribute__((vector_size(32)));
typedef long long dk_v4l __attribute__((vector_size(32)));

/* 2^k as a double for |k| < 1023 */
static inline double dk_pow2(int k) {
  int64_t bits = (int64_t)(k + 1023) << 52;
  double s;
  memcpy(&s, &bits, sizeof s);
  return s;
}

/* The power of two 2^-e that brings m (> 0, finite) into [0.5, 1); 1 otherwise. */
static inline double dk_unscale(double m) {
  if (!(m > 0) || !(m < INFINITY)) return 1.0;
  int e;
  frexp(m, &e);
  if (e > 1000) e = 1000;
  if (e < -1000) e = -1000;
  return dk_pow2(-e);
}

static inline double dk_inv(double n) { return n > 0 ? 1.0 / n : 0.0; }

/* Per real type: the largest |entry| of a row (NaN sticks: a NaN row takes the exact path),
 * the norm with double sums, and the exact cosine sum of a pair. */
#define DK_ROWS(SUF, REAL)                                                                    \
  static double dk_maxabs_##SUF(const REAL *v, int64_t F) {                                   \
    REAL m = 0;                                                                               \
    for (int64_t f = 0; f < F; ++f) {                                                         \
      REAL a = v[f] < 0 ? -v[f] : v[f];                                                       \
      m = (a > m || a != a) ? a : m;                                                          \
    }                                                                                         \
    return (double)m;                                                                         \
  }                                                                                           \
                                                                                              \
  static double dk_norm_##SUF(const REAL *v, int64_t F) {                                     \
    double s0 = 0, s1 = 0, s2 = 0, s3 = 0;                                                    \
    int64_t f = 0;                                                                            \
    for (; f + 4 <= F; f += 4) {                                                              \
      s0 += (double)v[f] * v[f];                                                              \
      s1 += (double)v[f + 1] * v[f + 1];                                                      \
      s2 += (double)v[f + 2] * v[f + 2];                                                      \
      s3 += (double)v[f + 3] * v[f + 3];                                                      \
    }                                                                                         \
    double s = (s0 + s2) + (s1 + s3);                                                         \
    for (; f < F; ++f) s += (double)v[f] * v[f];                                              \
    return sqrt(s);                                                                           \
  }                                                                                           \
                                                                                              \
  /* sum_f (x_f xs - y_f ys)^2 in double: the unit rows, unrounded (xs, ys: 1 / norms) */     \
  static double dk_exact_cos_##SUF(const REAL *x, double xs, const REAL *y, double ys,        \
                                   int64_t F) {                                               \
    double s0 = 0, s1 = 0, s2 = 0, s3 = 0;                                                    \
    int64_t f = 0;                                                                            \
    for (; f + 4 <= F; f += 4) {                                                              \
      double d0 = (double)x[f] * xs - (double)y[f] * ys;                                      \
      double d1 = (double)x[f + 1] * xs - (double)y[f + 1] * ys;                              \
      double d2 = (double)x[f + 2] * xs - (double)y[f + 2] * ys;                              \
      double d3 = (double)x[f + 3] * xs - (double)y[f + 3] * ys;                              \
      s0 += d0 * d0;                                                                          \
      s1 += d1 * d1;                                                                          \
      s2 += d2 * d2;                                                                          \
      s3 += d3 * d3;                                                                          \
    }                                                                                         \
    double s = (s0 + s2) + (s1 + s3);                                                         \
    for (; f < F; ++f) {                                                                      \
      double d = (double)x[f] * xs - (double)y[f] * ys;                                       \
      s += d * d;                                                                             \
    }                                                                                         \
    return s;                                                                                 \
  }                                                                                           \
                                                                                              \
  /* the unit row of v into u (zero stays zero); returns 1 / |v| in double */                 \
  static double dk_unit_##SUF(const REAL *v, int64_t F, REAL *u) {                            \
    const double inv = dk_inv(dk_norm_##SUF(v, F));                                           \
    for (int64_t f = 0; f < F; ++f) u[f] = (REAL)((double)v[f] * inv);                        \
    return inv;                                                                               \
  }
DK_ROWS(f32, float)
DK_ROWS(f64, double)

/* ---------------------------------------------------------------- exact Euclidean sums */
/* sum_f (x_f - y_f)^2 of float32 rows, in double (no scaling needed); *kout = 1 */
static double dk_exact_f32(const float *x, const float *y, int64_t F, double m, double *kout) {
  (void)m;
  *kout = 1.0;
  dk_v4d a0 = {0, 0, 0, 0}, a1 = {0, 0, 0, 0};
  int64_t f = 0;
  for (; f + 8 <= F; f += 8) {
    dk_v8f xv, yv;
    memcpy(&xv, x + f, sizeof xv);
    memcpy(&yv, y + f, sizeof yv);
    dk_v4d xl = {xv[0], xv[1], xv[2], xv[3]}, xh = {xv[4], xv[5], xv[6], xv[7]};
    dk_v4d yl = {yv[0], yv[1], yv[2], yv[3]}, yh = {yv[4], yv[5], yv[6], yv[7]};
    dk_v4d dl = xl - yl, dh = xh - yh;
    a0 += dl * dl;
    a1 += dh * dh;
  }
  double s = ((a0[0] + a1[0]) + (a0[1] + a1[1])) + ((a0[2] + a1[2]) + (a0[3] + a1[3]));
  for (; f < F; ++f) {
    double d = (double)x[f] - (double)y[f];
    s += d * d;
  }
  return s;
}

/* sum_f ((x_f - y_f) k)^2 of float64 rows, k = dk_unscale(m) returned in *kout: no overflow
 * (the result is s / k^2, its root sqrt(s) / k), no underflow that matters */
static double dk_exact_f64(const double *x, const double *y, int64_t F, double m, double *kout) {
  const double k = dk_unscale(m);
  *kout = k;
  dk_v4d a0 = {0, 0, 0, 0}, a1 = {0, 0, 0, 0};
  int64_t f = 0;
  for (; f + 8 <= F; f += 8) {
    dk_v4d x0, x1, y0, y1;
    memcpy(&x0, x + f, sizeof x0);
    memcpy(&x1, x + f + 4, sizeof x1);
    memcpy(&y0, y + f, sizeof y0);
    memcpy(&y1, y + f + 4, sizeof y1);
    dk_v4d d0 = (x0 - y0) * k, d1 = (x1 - y1) * k;
    a0 += d0 * d0;
    a1 += d1 * d1;
  }
  double s = ((a0[0] + a1[0]) + (a0[1] + a1[1])) + ((a0[2] + a1[2]) + (a0[3] + a1[3]));
  for (; f < F; ++f) {
    double d = (x[f] - y[f]) * k;
    s += d * d;
  }
  return s;
}

/* ---------------------------------------------------------------- forward */
#define DK_PACK(SUF, REAL, CW)                                                                \
  static void dk_pack_##SUF(const REAL *Y, int64_t C, int64_t F, REAL *Yp) {                  \
    const int64_t cblocks = (C + CW - 1) / CW;                                                \
    for (int64_t cb = 0; cb < cblocks; ++cb)                                                  \
      for (int l = 0; l < CW; ++l) {                                                          \
        const int64_t c = cb * CW + l < C ? cb * CW + l : C - 1; /* past C: the last */      \
        const REAL *y = Y + c * F;                                                            \
        REAL *dst = Yp + cb * F * CW + l;                                                     \
        for (int64_t f = 0; f < F; ++f) dst[f * CW] = y[f];                                   \
      }                                                                                       \
  }
DK_PACK(f32, float, 16)
DK_PACK(f64, double, 8)

/* tot[i][0..CW) += sum over f in [f0, f1) of (x_if - Yp[f][.])^2, f1 - f0 <= CHUNK */
#define DK_BLOCK(SUF, REAL, VEC, VL)                                                          \
  static void dk_block_##SUF(const REAL *const *xp, const REAL *yp, int64_t f0, int64_t f1,   \
                             double *tot) {                                                   \
    DK_CONTRACT_HERE                                                                          \
    VEC a[RB][2];                                                                             \
    for (int i = 0; i < RB; ++i) a[i][0] = a[i][1] = (VEC){0};                                \
    for (int64_t f = f0; f < f1; ++f) {                                                       \
      VEC y0, y1;                                                                             \
      memcpy(&y0, yp + f * 2 * VL, sizeof y0);                                                \
      memcpy(&y1, yp + f * 2 * VL + VL, sizeof y1);                                           \
      for (int i = 0; i < RB; ++i) {                                                          \
        const VEC xv = xp[i][f] - (VEC){0}; /* a broadcast (x - 0 is x, -0 included) */       \
        const VEC d0 = xv - y0, d1 = xv - y1;                                                 \
        a[i][0] += d0 * d0;                                                                   \
        a[i][1] += d1 * d1;                                                                   \
      }                                                                                       \
    }                                                                                         \
    REAL buf[RB * 2 * VL];                                                                    \
    for (int i = 0; i < RB; ++i) {                                                            \
      memcpy(buf + 2 * i * VL, &a[i][0], sizeof(VEC));                                        \
      memcpy(buf + 2 * i * VL + VL, &a[i][1], sizeof(VEC));                                   \
    }                                                                                         \
    for (int q = 0; q < RB * 2 * VL; ++q) tot[q] += (double)buf[q];                           \
  }
DK_CONTRACT_BEGIN
DK_BLOCK(f32, float, dk_v8f, 8)
DK_BLOCK(f64, double, dk_v4d, 4)
DK_CONTRACT_END

typedef struct {
  const void *X, *Y;  /* the rows (cosine: before normalisation) */
  const void *Yp;     /* Y (cosine: its unit rows) packed by column blocks */
  const double *ymax; /* per (packed) column: the largest |entry| (cosine: of the unit row) */
  const double *yinv; /* cosine: 1 / |y| per column in double */
  const unsigned char *ybig, *yzero; /* per column block: a huge column, a zero column */
  void *out;
  int64_t R, C, F;
  double recheck;
  int mode, bad;
  int64_t *next; /* shared: the next row block */
} dk_job;

#define DK_FWD(SUF, REAL, VL, BIG, ROOT)                                                      \
  static void *dk_fwd_worker_##SUF(void *arg) {                                               \
    dk_job *job = (dk_job *)arg;                                                              \
    const REAL *X = (const REAL *)job->X, *Y = (const REAL *)job->Y;                          \
    const REAL *Yp = (const REAL *)job->Yp;                                                   \
    REAL *out = (REAL *)job->out;                                                             \
    const int64_t R = job->R, C = job->C, F = job->F, CW = 2 * VL;                            \
    const int64_t cblocks = (C + CW - 1) / CW;                                                \
    const int cosine = job->mode == DK_COSINE;                                                \
    REAL *xbuf = NULL; /* cosine: the block's unit rows */                                    \
    if (cosine && !(xbuf = (REAL *)malloc(sizeof(REAL) * RB * F))) {                          \
      job->bad = ORCA_NOMEM;                                                                  \
      return NULL;                                                                            \
    }                                                                                         \
    double tot[RB * 2 * VL];                                                                  \
    for (int64_t b; (b = take_next(job->next)) * RB < R;) {                                   \
      const int64_t r0 = b * RB;                                                              \
      const int nr = (int)(R - r0 < RB ? R - r0 : RB);                                        \
      const REAL *xr[RB], *xp[RB];                                                            \
      double xmax[RB], xinv[RB];                                                              \
      for (int i = 0; i < RB; ++i) {                                                          \
        xr[i] = X + (r0 + (i < nr ? i : nr - 1)) * F; /* rows past R replay the last */       \
        xp[i] = xr[i];                                                                        \
        if (cosine) {                                                                         \
          xinv[i] = dk_unit_##SUF(xr[i], F, xbuf + i * F);                                    \
          xp[i] = xbuf + i * F;                                                               \
        }                                                                                     \
        xmax[i] = dk_maxabs_##SUF(xp[i], F);                                                  \
      }                                                                                       \
      for (int64_t cb = 0; cb < cblocks; ++cb) {                                              \
        const REAL *yp = Yp + cb * F * CW;                                                    \
        for (int k = 0; k < RB * CW; ++k) tot[k] = 0;                                         \
        for (int64_t f0 = 0; f0 < F; f0 += CHUNK)                                             \
          dk_block_##SUF(xp, yp, f0, f0 + CHUNK < F ? f0 + CHUNK : F, tot);                   \
        const int64_t c0 = cb * CW, nc = C - c0 < CW ? C - c0 : CW;                           \
        for (int i = 0; i < nr; ++i) {                                                        \
          REAL *o = out + (r0 + i) * C + c0;                                                  \
          const double *t = tot + i * CW, *ym = job->ymax + c0;                               \
          /* a huge entry (or inf, NaN): the fast sum may have overflowed; a tiny sum: its */ \
          /* squares may have underflowed (cosine: the unit rows' rounding shows) */          \
          int fix = !(xmax[i] <= BIG) || job->ybig[cb];                                       \
          dk_v4l tiny = {0, 0, 0, 0};                                                         \
          for (int q = 0; q < CW; q += 4) {                                                   \
            dk_v4d tv;                                                                        \
            memcpy(&tv, t + q, sizeof tv);                                                    \
            tiny |= tv < job->recheck;                                                        \
          }                                                                                   \
          fix |= (tiny[0] | tiny[1] | tiny[2] | tiny[3]) != 0;                                \
          if (cosine) {                                                                       \
            const int zx = xmax[i] == 0;                                                      \
            if (!fix && !zx && !job->yzero[cb] && nc == CW) {                                 \
              for (int l = 0; l < CW; ++l) {                                                  \
                const double h = t[l] * 0.5;                                                  \
                o[l] = (REAL)(h > 2 ? 2 : h);                                                 \
              }                                                                               \
              continue;                                                                       \
            }                                                                                 \
            for (int64_t l = 0; l < nc; ++l) {                                                \
              double s = t[l];                                                                \
              if (s < job->recheck)                                                           \
                s = dk_exact_cos_##SUF(xr[i], xinv[i], Y + (c0 + l) * F, job->yinv[c0 + l],   \
                                       F);                                                    \
              s *= 0.5;                                                                       \
              s = s < 0 ? 0 : (s > 2 ? 2 : s);                                                \
              o[l] = (REAL)((zx || ym[l] == 0) ? 1.0 : s);                                    \
            }                                                                                 \
            continue;                                                                         \
          }                                                                                   \
          if (!fix && nc == CW) {                                                             \
            if (job->mode == DK_ROOT)                                                         \
              for (int l = 0; l < CW; ++l) o[l] = ROOT(t[l]);                                 \
            else                                                                              \
              for (int l = 0; l < CW; ++l) o[l] = (REAL)t[l];                                 \
            continue;                                                                         \
          }                                                                                   \
          for (int64_t l = 0; l < nc; ++l) {                                                  \
            double s = t[l];                                                                  \
            const double mp = xmax[i] > ym[l] ? xmax[i] : ym[l];                              \
            if (!(mp <= BIG) || s < job->recheck) {                                           \
              double k; /* the exact sum is of (x - y) k */                                   \
              s = dk_exact_##SUF(xr[i], Y + (c0 + l) * F, F, mp, &k);                         \
              o[l] = (REAL)(job->mode == DK_ROOT ? sqrt(s) / k : (s / k) / k);                \
            } else {                                                                          \
              o[l] = job->mode == DK_ROOT ? ROOT(s) : (REAL)s;                                \
            }                                                                                 \
          }                                                                                   \
        }                                                                                     \
      }                                                                                       \
    }                                                                                         \
    free(xbuf);                                                                               \
    return NULL;                                                                              \
  }                                                                                           \
                                                                                              \
  int euclid_fwd_##SUF(const REAL *X, int64_t R, const REAL *Y, int64_t C, int64_t F,         \
                       double recheck, int mode, REAL *out, int n_threads) {                  \
    if (!sizes_ok(R, C, F) || C < 1 || mode < 0 || mode > 2) return ORCA_BADARG;              \
    if (R == 0) return ORCA_OK;                                                               \
    const int64_t CW = 2 * VL, cblocks = (C + CW - 1) / CW;                                   \
    double *ymax = (double *)malloc(sizeof(double) * (cblocks * CW + C));                     \
    unsigned char *ybig = (unsigned char *)calloc((size_t)cblocks, 2);                        \
    REAL *Yp = (REAL *)malloc(sizeof(REAL) * cblocks * CW * F);                               \
    REAL *Yu = mode == DK_COSINE ? (REAL *)malloc(sizeof(REAL) * C * F) : NULL;               \
    if (!ymax || !ybig || !Yp || (mode == DK_COSINE && !Yu)) {                                \
      free(ymax); free(ybig); free(Yp); free(Yu);                                             \
      return ORCA_NOMEM;                                                                      \
    }                                                                                         \
    double *yinv = ymax + cblocks * CW;                                                       \
    unsigned char *yzero = ybig + cblocks;                                                    \
    const REAL *Ys = Y; /* the rows the fast path reads */                                    \
    if (Yu) {                                                                                 \
      for (int64_t c = 0; c < C; ++c) yinv[c] = dk_unit_##SUF(Y + c * F, F, Yu + c * F);      \
      Ys = Yu;                                                                                \
    }                                                                                         \
    for (int64_t c = 0; c < cblocks * CW; ++c) { /* padded columns: the last one's */        \
      ymax[c] = c < C ? dk_maxabs_##SUF(Ys + c * F, F) : ymax[C - 1];                         \
      ybig[c / CW] |= !(ymax[c] <= BIG);                                                      \
      yzero[c / CW] |= ymax[c] == 0;                                                          \
    }                                                                                         \
    dk_pack_##SUF(Ys, C, F, Yp);                                                              \
    const int nt = clamp_threads(n_threads, (R + RB - 1) / RB);                               \
    dk_job jobs[MAX_THREADS];                                                                 \
    int64_t next = 0;                                                                         \
    for (int k = 0; k < nt; ++k)                                                              \
      jobs[k] = (dk_job){X, Y, Yp, ymax, yinv, ybig, yzero, out, R, C, F, recheck, mode, 0,   \
                         &next};                                                              \
    run_threads(dk_fwd_worker_##SUF, jobs, sizeof jobs[0], nt);                               \
    free(ymax);                                                                               \
    free(ybig);                                                                               \
    free(Yp);                                                                                 \
    free(Yu);                                                                                 \
    int bad = 0;                                                                              \
    for (int k = 0; k < nt; ++k) if (jobs[k].bad > bad) bad = jobs[k].bad;                    \
    return bad;                                                                               \
  }

/* float32 roots: the double sum rounded to float32, then sqrtf: within 3/4 ulp (a vector
 * sqrtf is about twice as fast as sqrt here) */
#define DK_ROOT_F32(s) sqrtf((float)(s))
#define DK_ROOT_F64(s) sqrt(s)
DK_FWD(f32, float, 8, 1099511627776.0 /* 2^40 */, DK_ROOT_F32)
DK_FWD(f64, double, 4, 2.5822498780869086e120 /* 2^400 */, DK_ROOT_F64)

/* ---------------------------------------------------------------- backward */
typedef struct {
  const void *X, *Y, *W;
  void *gx, *gy; /* gy: this thread's own (C, F) buffer */
  int64_t R, C, F;
  int bad;
  int64_t *next;
} dk_bjob;

#define DK_BWD(SUF, REAL, VEC, VL)                                                            \
  static void *dk_bwd_worker_##SUF(void *arg) {                                               \
    DK_CONTRACT_HERE                                                                          \
    dk_bjob *job = (dk_bjob *)arg;                                                            \
    const REAL *X = (const REAL *)job->X, *Y = (const REAL *)job->Y, *W = (const REAL *)job->W; \
    REAL *gx = (REAL *)job->gx, *gy = (REAL *)job->gy;                                        \
    const int64_t R = job->R, C = job->C, F = job->F, Fv = F - F % VL;                        \
    for (int64_t b; (b = take_next(job->next)) * RB < R;) {                                   \
      const int64_t r0 = b * RB;                                                              \
      const int nr = (int)(R - r0 < RB ? R - r0 : RB);                                        \
      const REAL *xp[RB], *wp[RB];                                                            \
      REAL zero_w = 0;                                                                        \
      for (int i = 0; i < RB; ++i) {                                                          \
        xp[i] = X + (r0 + (i < nr ? i : nr - 1)) * F;                                         \
        wp[i] = i < nr ? W + (r0 + i) * C : NULL; /* rows past R carry no weight */           \
      }                                                                                       \
      for (int64_t f = 0; f < Fv; f += VL) {                                                  \
        VEC xv[RB], ga[RB];                                                                   \
        for (int i = 0; i < RB; ++i) {                                                        \
          memcpy(&xv[i], xp[i] + f, sizeof(VEC));                                             \
          ga[i] = (VEC){0};                                                                   \
        }                                                                                     \
        for (int64_t c = 0; c < C; ++c) {                                                     \
          VEC yv, gv, t = (VEC){0};                                                           \
          memcpy(&yv, Y + c * F + f, sizeof(VEC));                                            \
          for (int i = 0; i < RB; ++i) {                                                      \
            const REAL w = wp[i] ? wp[i][c] : zero_w;                                         \
            VEC wd = (xv[i] - yv) * w;                                                        \
            ga[i] += wd;                                                                      \
            t += wd;                                                                          \
          }                                                                                   \
          memcpy(&gv, gy + c * F + f, sizeof(VEC));                                           \
          gv -= t;                                                                            \
          memcpy(gy + c * F + f, &gv, sizeof(VEC));                                           \
        }                                                                                     \
        for (int i = 0; i < nr; ++i) memcpy(gx + (r0 + i) * F + f, &ga[i], sizeof(VEC));      \
      }                                                                                       \
      for (int64_t f = Fv; f < F; ++f) {                                                      \
        REAL ga[RB] = {0};                                                                    \
        for (int64_t c = 0; c < C; ++c) {                                                     \
          REAL t = 0;                                                                         \
          for (int i = 0; i < nr; ++i) {                                                      \
            REAL wd = (xp[i][f] - Y[c * F + f]) * wp[i][c];                                   \
            ga[i] += wd;                                                                      \
            t += wd;                                                                          \
          }                                                                                   \
          gy[c * F + f] -= t;                                                                 \
        }                                                                                     \
        for (int i = 0; i < nr; ++i) gx[(r0 + i) * F + f] = ga[i];                            \
      }                                                                                       \
    }                                                                                         \
    return NULL;                                                                              \
  }                                                                                           \
                                                                                              \
  int euclid_bwd_##SUF(const REAL *X, int64_t R, const REAL *Y, int64_t C, int64_t F,         \
                       const REAL *W, REAL *gx, REAL *gy, int n_threads) {                    \
    if (!sizes_ok(R, C, F) || C < 1) return ORCA_BADARG;                                      \
    memset(gy, 0, sizeof(REAL) * C * F);                                                      \
    if (R == 0) return ORCA_OK;                                                               \
    int nt = clamp_threads(n_threads, (R + RB - 1) / RB);                                     \
    dk_bjob jobs[MAX_THREADS];                                                                \
    REAL *bufs[MAX_THREADS] = {0};                                                            \
    int64_t next = 0;                                                                         \
    for (int k = 1; k < nt; ++k) { /* every other thread sums into a buffer of its own */     \
      bufs[k] = (REAL *)calloc((size_t)(C * F), sizeof(REAL));                                \
      if (!bufs[k]) { nt = k; break; }                                                        \
    }                                                                                         \
    for (int k = 0; k < nt; ++k)                                                              \
      jobs[k] = (dk_bjob){X, Y, W, gx, k ? bufs[k] : gy, R, C, F, 0, &next};                  \
    run_threads(dk_bwd_worker_##SUF, jobs, sizeof jobs[0], nt);                               \
    for (int k = 1; k < nt; ++k) {                                                            \
      for (int64_t e = 0; e < C * F; ++e) gy[e] += bufs[k][e];                                \
      free(bufs[k]);                                                                          \
    }                                                                                         \
    return ORCA_OK;                                                                           \
  }

DK_CONTRACT_BEGIN
DK_BWD(f32, float, dk_v8f, 8)
DK_BWD(f64, double, dk_v4d, 4)
DK_CONTRACT_END
