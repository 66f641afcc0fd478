/*
 * TemporalOT rewards on CPU: masked entropic OT (Sinkhorn) on the band only, batched over
 * independent problems, computed in double whatever the input type.
 *
 * The iterations are those of the torch path (_sinkhorn.py), which equal the reference's
 * log-domain loop: iteration 0 in log space from f = 0,
 *   g_j = log b_j - LSE_t(logk[t][j]),   f_t = log a_t - LSE_j(logk[t][j] + g_j),
 * then K = exp(max(logk + f + g, -700)), u = v = 1 and, for it = 1 .. iters - 1,
 *   v_j = b_j / sum_t K[t][j] u_t,   u_t = a_t / sum_j K[t][j] v_j,
 * folding u, v back into f, g (and recomputing K) every ABSORB iterations. The reward is
 * r_t = -u_t sum_j K[t][j] cost[t][j] v_j. logk = -cost / reg on the band, -inf off it
 * (the caller guarantees that every valid column has a band entry, so off-band entries
 * carry exactly nothing in the reference either).
 *
 * A problem with a NaN or -inf among its valid costs (on the band or off it) gets NaN at
 * its valid rows; a +inf cost on the band is a kernel entry clamped to e^-700, as in the
 * torch path, so that row's reward is -inf.
 *
 * Each row's band is one run of columns [start_t, start_t + width_t) (width 0: a padded
 * row), and each column's one run of rows. K is kept twice, by row windows and by column
 * windows (widths rounded up to 8 with zeros), so both products are short dot products
 * of contiguous vectors. Marginals: a_t = 1 / m over the m rows with a band, b_j = 1 / n
 * over the n columns the band reaches.
 */
#include "common.h"

#define PAD8(x) (((x) + 7) & ~(int64_t)7)
/* Iterations between absorptions of u, v into f, g (the torch path: 10, for float32). In
 * double, one iteration changes u or v by at most a factor max(T, N) (after iteration 0
 * every column sum lies in [b_j / T, 1], every row sum is a_t), so 25 iterations stay far
 * from overflow; the result is the same up to rounding. */
#define ABSORB 25

/* The run of rows of every column: first row cst[j] (-1: none) and height cht[j]. */
static void col_runs(const int64_t *st, const int64_t *wd, int64_t T, int64_t N, int64_t *cst,
                     int64_t *cht) {
  for (int64_t j = 0; j < N; ++j) { cst[j] = -1; cht[j] = 0; }
  for (int64_t t = 0; t < T; ++t)
    for (int64_t k = 0; k < wd[t]; ++k) {
      const int64_t j = st[t] + k;
      if (cst[j] < 0) cst[j] = t;
      cht[j] = t - cst[j] + 1;
    }
}

typedef struct {
  const void *cost;
  const int64_t *start, *width;
  void *out;
  int64_t B, T, N, stride, iters, b0, b1;
  double reg;
  int f64, bad;
  int64_t *next; /* shared: the next problem (up to b1) */
} tob_job;

static void tob_problem(const tob_job *job, int64_t p, double *buf, int64_t Wp, int64_t Hp) {
  const int64_t T = job->T, N = job->N;
  const int64_t *st = job->start + p * job->stride, *wd = job->width + p * job->stride;
  /* scratch layout (every window padded to a multiple of 8 with zeros) */
  double *ckr = buf;               /* T x Wp costs on the row windows */
  double *lkr = ckr + T * Wp;      /* T x Wp log kernel, row windows (-inf beyond) */
  double *Kr = lkr + T * Wp;       /* T x Wp */
  double *lkc = Kr + T * Wp;       /* N x Hp log kernel, column windows */
  double *Kc = lkc + N * Hp;       /* N x Hp */
  double *fext = Kc + N * Hp;      /* Hp pad, T values, Hp pad */
  double *gext = fext + T + 2 * Hp; /* Wp pad, N values, Wp pad */
  double *uext = gext + N + 2 * Wp; /* the same layouts for u and v */
  double *vext = uext + T + 2 * Hp;
  double *tmp = vext + N + 2 * Wp; /* max(T, N, Wp, Hp) values */
  int64_t *cst = (int64_t *)(tmp + (T > N ? T : N) + Wp + Hp), *cht = cst + N;
  double *f = fext + Hp, *g = gext + Wp, *u = uext + Hp, *v = vext + Wp;
  const double neg = -1.0 / job->reg;
  int64_t m = 0, n = 0;
  col_runs(st, wd, T, N, cst, cht);
  for (int64_t t = 0; t < T; ++t) {
    if (wd[t] > 0) {
      ++m;
      if (st[t] + wd[t] > n) n = st[t] + wd[t];
    }
  }
  /* a NaN or -inf among the valid costs (rows with a band, columns < n; off the band too):
   * NaN rewards for this problem, at its valid rows */
  int poison = 0;
  for (int64_t t = 0; t < T; ++t) {
    if (wd[t] == 0) continue;
    const int64_t row = (p * T + t) * N;
    if (job->f64) {
      const double *c = (const double *)job->cost + row;
      for (int64_t j = 0; j < n; ++j) poison |= !(c[j] > -INFINITY);
    } else {
      const float *c = (const float *)job->cost + row;
      for (int64_t j = 0; j < n; ++j) poison |= !(c[j] > -INFINITY);
    }
  }
  if (poison) {
    for (int64_t t = 0; t < T; ++t) {
      const double r = wd[t] > 0 ? NAN : 0.0;
      if (job->f64) ((double *)job->out)[p * T + t] = r;
      else ((float *)job->out)[p * T + t] = (float)r;
    }
    ((tob_job *)job)->bad = ORCA_NONFINITE;
    return;
  }
  const double loga = -log((double)m), logb = -log((double)n), a = 1.0 / m, b = 1.0 / n;
  memset(fext, 0, sizeof(double) * (T + 2 * Hp));
  memset(gext, 0, sizeof(double) * (N + 2 * Wp));
  memset(uext, 0, sizeof(double) * (T + 2 * Hp));
  memset(vext, 0, sizeof(double) * (N + 2 * Wp));
  /* costs and log kernel by rows and by columns */
  for (int64_t t = 0; t < T; ++t) {
    double *cr = ckr + t * Wp, *lr = lkr + t * Wp;
    const int64_t row = (p * T + t) * N + st[t];
    for (int64_t k = 0; k < Wp; ++k) {
      double c = 0;
      if (k < wd[t])
        c = job->f64 ? ((const double *)job->cost)[row + k] : (double)((const float *)job->cost)[row + k];
      cr[k] = c;
      lr[k] = k < wd[t] ? c * neg : -INFINITY;
    }
  }
  for (int64_t j = 0; j < N; ++j) {
    double *lc = lkc + j * Hp;
    for (int64_t h = 0; h < Hp; ++h) {
      double l = -INFINITY;
      if (h < cht[j]) {
        const int64_t t = cst[j] + h, k = j - st[t];
        l = (k >= 0 && k < wd[t]) ? lkr[t * Wp + k] : -INFINITY; /* a gap in the run */
      }
      lc[h] = l;
    }
  }
  /* iteration 0 in log space (f = 0 on the rows with a band) */
  for (int64_t j = 0; j < N; ++j) {
    if (cht[j] == 0) continue;
    const double *lc = lkc + j * Hp;
    double mx = -INFINITY;
    for (int64_t h = 0; h < Hp; ++h) mx = lc[h] > mx ? lc[h] : mx;
    for (int64_t h = 0; h < Hp; ++h) tmp[h] = orca_exp(lc[h] - mx);
    double s = 0;
    for (int64_t h = 0; h < Hp; ++h) s += tmp[h];
    g[j] = logb - (mx + log(s));
  }
  for (int64_t t = 0; t < T; ++t) {
    if (wd[t] == 0) continue;
    const double *lr = lkr + t * Wp, *gw = g + st[t];
    double mx = -INFINITY;
    for (int64_t k = 0; k < Wp; ++k) tmp[k] = lr[k] + gw[k];
    for (int64_t k = 0; k < Wp; ++k) mx = tmp[k] > mx ? tmp[k] : mx;
    for (int64_t k = 0; k < Wp; ++k) tmp[k] = orca_exp(tmp[k] - mx);
    double s = 0;
    for (int64_t k = 0; k < Wp; ++k) s += tmp[k];
    f[t] = loga - (mx + log(s));
  }
  const int64_t iters = job->iters;
  for (int64_t it = 0; it < iters; ++it) {
    if (it == 0 || (it % ABSORB == 1 && it > 1)) { /* (re)compute K from f, g; u = v = 1 */
      for (int64_t t = 0; t < T; ++t) {
        double *restrict K = Kr + t * Wp;
        const double *restrict lr = lkr + t * Wp, *restrict gw = g + st[t];
        const double ft = f[t];
        for (int64_t k = 0; k < Wp; ++k) {
          double x = lr[k] + ft + gw[k];
          x = x < -700.0 ? -700.0 : x;
          double e = orca_exp(x);
          K[k] = k < wd[t] ? e : 0.0;
        }
      }
      for (int64_t j = 0; j < N; ++j) { /* the same entries, read by columns */
        double *K = Kc + j * Hp;
        const double *lc = lkc + j * Hp;
        const int64_t t0 = cht[j] > 0 ? cst[j] : 0;
        for (int64_t h = 0; h < Hp; ++h) {
          const int64_t t = t0 + h < T ? t0 + h : T - 1, k = j - st[t];
          K[h] = (lc[h] > -INFINITY && k >= 0 && k < Wp) ? Kr[t * Wp + k] : 0.0;
        }
      }
      for (int64_t t = 0; t < T; ++t) u[t] = wd[t] > 0 ? 1.0 : 0.0;
      for (int64_t j = 0; j < N; ++j) v[j] = cht[j] > 0 ? 1.0 : 0.0;
      if (it == 0) continue;
    }
    for (int64_t j = 0; j < N; ++j) {
      if (cht[j] == 0) continue;
      double s = dot8(Kc + j * Hp, u + cst[j], Hp);
      v[j] = b / (s < 1e-300 ? 1e-300 : s); /* (a NaN stays NaN) */
    }
    for (int64_t t = 0; t < T; ++t) {
      if (wd[t] == 0) continue;
      double s = dot8(Kr + t * Wp, v + st[t], Wp);
      u[t] = a / (s < 1e-300 ? 1e-300 : s);
    }
    if (it % ABSORB == 0 && it + 1 < iters) { /* absorb u, v into the potentials */
      for (int64_t t = 0; t < T; ++t) tmp[t] = wd[t] > 0 ? orca_log(u[t]) : 0.0;
      for (int64_t t = 0; t < T; ++t) f[t] += tmp[t];
      for (int64_t j = 0; j < N; ++j) tmp[j] = cht[j] > 0 ? orca_log(v[j]) : 0.0;
      for (int64_t j = 0; j < N; ++j) g[j] += tmp[j];
    }
  }
  /* rewards */
  int bad = 0;
  for (int64_t t = 0; t < T; ++t) {
    double r = 0;
    if (wd[t] > 0) {
      const double *K = Kr + t * Wp, *cr = ckr + t * Wp, *vw = v + st[t];
      for (int64_t k = 0; k < Wp; ++k) tmp[k] = K[k] * cr[k];
      r = -u[t] * dot8(tmp, vw, Wp);
      bad |= !(r > -INFINITY && r < INFINITY);
    }
    if (job->f64) ((double *)job->out)[p * T + t] = r;
    else ((float *)job->out)[p * T + t] = (float)r;
  }
  if (bad) ((tob_job *)job)->bad = ORCA_NONFINITE;
}

static int64_t tob_max_width(const int64_t *width, int64_t count) {
  int64_t mx = 1;
  for (int64_t i = 0; i < count; ++i) mx = width[i] > mx ? width[i] : mx;
  return mx;
}

static void *tob_worker(void *arg) {
  tob_job *job = (tob_job *)arg;
  const int64_t T = job->T, N = job->N;
  const int64_t cnt = job->stride ? job->B * T : T;
  const int64_t Wp = PAD8(tob_max_width(job->width, cnt));
  int64_t *runs = (int64_t *)malloc(sizeof(int64_t) * 2 * N);
  if (!runs) { job->bad = ORCA_NOMEM; return NULL; }
  int64_t hmax = 1;
  for (int64_t p = 0; p < (job->stride ? job->B : 1); ++p) {
    col_runs(job->start + p * job->stride, job->width + p * job->stride, T, N, runs, runs + N);
    for (int64_t j = 0; j < N; ++j) hmax = runs[N + j] > hmax ? runs[N + j] : hmax;
  }
  free(runs);
  const int64_t Hp = PAD8(hmax);
  const size_t doubles = 3 * T * Wp + 2 * N * Hp + 2 * (T + 2 * Hp) + 2 * (N + 2 * Wp) +
                         (T > N ? T : N) + Wp + Hp;
  double *buf = (double *)malloc(sizeof(double) * doubles + sizeof(int64_t) * 2 * N);
  if (!buf) { job->bad = ORCA_NOMEM; return NULL; }
  for (int64_t p; (p = take_next(job->next)) < job->b1;) tob_problem(job, p, buf, Wp, Hp);
  free(buf);
  return NULL;
}

/* Validates the band: every run inside [0, N), widths in [0, N], each column covered by one
 * contiguous run of rows, and at least one row with a band. */
static int tob_band_ok(const int64_t *start, const int64_t *width, int64_t T, int64_t N) {
  int64_t rows = 0;
  for (int64_t t = 0; t < T; ++t) {
    if (width[t] < 0 || width[t] > N) return 0;
    if (width[t] == 0) continue;
    if (start[t] < 0 || start[t] + width[t] > N) return 0;
    ++rows;
  }
  return rows > 0;
}

static int temporal_ot_band(const void *cost, int64_t B, int64_t T, int64_t N, const int64_t *start,
                            const int64_t *width, int64_t stride, double reg, int64_t iters, void *out,
                            int f64, int n_threads) {
  if (!sizes_ok(B, T, N) || !(reg > 0) || iters < 1 || (stride != 0 && stride != T)) return ORCA_BADARG;
  for (int64_t p = 0; p < (stride ? B : (B > 0 ? 1 : 0)); ++p)
    if (!tob_band_ok(start + p * stride, width + p * stride, T, N)) return ORCA_BADARG;
  if (B == 0) return ORCA_OK;
  const int nt = clamp_threads(n_threads, B);
  tob_job jobs[MAX_THREADS];
  int64_t next = 0;
  for (int i = 0; i < nt; ++i)
    jobs[i] = (tob_job){cost, start, width, out, B, T, N, stride, iters, 0, B, reg, f64, 0, &next};
  run_threads(tob_worker, jobs, sizeof jobs[0], nt);
  int bad = 0;
  for (int i = 0; i < nt; ++i) if (jobs[i].bad > bad) bad = jobs[i].bad;
  return bad;
}

int temporal_ot_band_f32(const float *cost, int64_t B, int64_t T, int64_t N, const int64_t *start,
                         const int64_t *width, int64_t stride, double reg, int64_t iters, float *out,
                         int n_threads) {
  return temporal_ot_band(cost, B, T, N, start, width, stride, reg, iters, out, 0, n_threads);
}

int temporal_ot_band_f64(const double *cost, int64_t B, int64_t T, int64_t N, const int64_t *start,
                         const int64_t *width, int64_t stride, double reg, int64_t iters, double *out,
                         int n_threads) {
  return temporal_ot_band(cost, B, T, N, start, width, stride, reg, iters, out, 1, n_threads);
}
