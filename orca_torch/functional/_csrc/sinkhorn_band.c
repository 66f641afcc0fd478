/*
 * TemporalOT rewards on CPU: masked entropic OT (Sinkhorn) on the band only, batched over
 * independent problems, computed in double whatever the input type.
 *
 * The iterations are those of the torch path (_sinkhorn.py), which equal the reference's
 * log-domain loop: iteration 0 in log space from f = 0,
 *   g_j = log b_j - LSE_t(logk[t][j]),   f_t = log a_t - LSE_j(logk[t][j] + g_j),
 * then K = exp(max(logk + f + g, -700)), u = v = 1 and, for it = 1 .. iters - 1,
 *   v_j = b_j / sum_t K[t][j] u_t,   u_t = a_t / sum_j K[t][j] v_j,
 * folding u, v back into f, g (and recomputing K) every 10 iterations. The reward is
 * r_t = -u_t sum_j K[t][j] cost[t][j] v_j. logk = -cost / reg on the band, -inf off it
 * (the caller guarantees that every valid column has a band entry, so off-band entries
 * carry exactly nothing in the reference either).
 *
 * Each row's band is one run of columns [start_t, start_t + width_t) (width 0: a padded
 * row), and each column's one run of rows. K is kept twice, by row windows and by column
 * windows (widths rounded up to 8 with zeros), so both products are short dot products
 * of contiguous vectors. Marginals: a_t = 1 / m over the m rows with a band, b_j = 1 / n
 * over the n columns the band reaches.
 */
#include "common.h"

#define PAD8(x) (((x) + 7) & ~(int64_t)7)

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
} tob_job;

static inline double dot(const double *a, const double *b, int64_t n) {
  double s = 0;
  for (int64_t k = 0; k < n; ++k) s += a[k] * b[k];
  return s;
}

static void tob_problem(const tob_job *job, int64_t p, double *buf, int64_t Wp, int64_t Hp) {
  const int64_t T = job->T, N = job->N;
  const int64_t *st = job->start + p * job->stride, *wd = job->width + p * job->stride;
  /* scratch layout */
  double *ckr = buf;              /* T x Wp costs on the row windows */
  double *lkr = ckr + T * Wp;     /* T x Wp log kernel, row windows */
  double *Kr = lkr + T * Wp;      /* T x Wp */
  double *lkc = Kr + T * Wp;      /* N x Hp log kernel, column windows */
  double *Kc = lkc + N * Hp;      /* N x Hp */
  double *f = Kc + N * Hp, *g = f + T;
  double *uext = g + N;           /* Hp zeros, T values, Hp zeros */
  double *vext = uext + T + 2 * Hp; /* Wp zeros, N values, Wp zeros */
  int64_t *cst = (int64_t *)(vext + N + 2 * Wp), *cht = cst + N;
  double *u = uext + Hp, *v = vext + Wp;
  const double neg = -1.0 / job->reg;
  int64_t m = 0, n = 0;
  col_runs(st, wd, T, N, cst, cht);
  for (int64_t t = 0; t < T; ++t) {
    if (wd[t] > 0) {
      ++m;
      if (st[t] + wd[t] > n) n = st[t] + wd[t];
    }
  }
  const double loga = -log((double)m), logb = -log((double)n), a = 1.0 / m, b = 1.0 / n;
  /* costs and log kernel by rows and by columns (zeros beyond each window) */
  for (int64_t t = 0; t < T; ++t) {
    double *cr = ckr + t * Wp, *lr = lkr + t * Wp;
    for (int64_t k = 0; k < Wp; ++k) {
      double c = 0;
      if (k < wd[t]) {
        const int64_t idx = (p * T + t) * N + st[t] + k;
        c = job->f64 ? ((const double *)job->cost)[idx] : (double)((const float *)job->cost)[idx];
      }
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
    if (cht[j] == 0) { g[j] = -INFINITY; continue; }
    const double *lc = lkc + j * Hp;
    double mx = -INFINITY, s = 0;
    for (int64_t h = 0; h < cht[j]; ++h) mx = lc[h] > mx ? lc[h] : mx;
    for (int64_t h = 0; h < cht[j]; ++h) s += orca_exp(lc[h] - mx);
    g[j] = logb - (mx + log(s));
  }
  for (int64_t t = 0; t < T; ++t) {
    if (wd[t] == 0) { f[t] = -INFINITY; continue; }
    const double *lr = lkr + t * Wp;
    double mx = -INFINITY, s = 0;
    for (int64_t k = 0; k < wd[t]; ++k) {
      double x = lr[k] + g[st[t] + k];
      mx = x > mx ? x : mx;
    }
    for (int64_t k = 0; k < wd[t]; ++k) s += orca_exp(lr[k] + g[st[t] + k] - mx);
    f[t] = loga - (mx + log(s));
  }
  for (int64_t k = 0; k < Hp; ++k) { uext[k] = 0; uext[Hp + T + k] = 0; }
  for (int64_t k = 0; k < Wp; ++k) { vext[k] = 0; vext[Wp + N + k] = 0; }
  const int64_t iters = job->iters;
  for (int64_t it = 0; it < iters; ++it) {
    if (it == 0 || (it % 10 == 1 && it > 1)) { /* (re)compute K from f, g; u = v = 1 */
      for (int64_t t = 0; t < T; ++t) {
        double *K = Kr + t * Wp;
        const double *lr = lkr + t * Wp;
        const double *gw = g + st[t];
        const double ft = f[t];
        if (wd[t] == 0) { for (int64_t k = 0; k < Wp; ++k) K[k] = 0; continue; }
        for (int64_t k = 0; k < Wp; ++k) {
          double x = k < wd[t] ? lr[k] + ft + gw[k < wd[t] ? k : 0] : -INFINITY;
          x = x < -700.0 ? -700.0 : x;
          K[k] = k < wd[t] ? orca_exp(x) : 0.0;
        }
      }
      for (int64_t j = 0; j < N; ++j) {
        double *K = Kc + j * Hp;
        const double *lc = lkc + j * Hp;
        const double gj = g[j];
        if (cht[j] == 0) { for (int64_t h = 0; h < Hp; ++h) K[h] = 0; continue; }
        const double *fw = f + cst[j];
        for (int64_t h = 0; h < Hp; ++h) {
          double x = h < cht[j] ? lc[h] + fw[h < cht[j] ? h : 0] + gj : -INFINITY;
          x = x < -700.0 ? -700.0 : x;
          K[h] = h < cht[j] ? orca_exp(x) : 0.0;
        }
      }
      for (int64_t t = 0; t < T; ++t) u[t] = wd[t] > 0 ? 1.0 : 0.0;
      for (int64_t j = 0; j < N; ++j) v[j] = cht[j] > 0 ? 1.0 : 0.0;
      if (it == 0) continue;
    }
    for (int64_t j = 0; j < N; ++j) {
      if (cht[j] == 0) continue;
      double s = dot(Kc + j * Hp, u + cst[j], Hp);
      v[j] = b / (s > 1e-300 ? s : 1e-300);
    }
    for (int64_t t = 0; t < T; ++t) {
      if (wd[t] == 0) continue;
      double s = dot(Kr + t * Wp, v + st[t], Wp);
      u[t] = a / (s > 1e-300 ? s : 1e-300);
    }
    if (it % 10 == 0 && it + 1 < iters) { /* absorb u, v into the potentials */
      for (int64_t t = 0; t < T; ++t) if (wd[t] > 0) f[t] += log(u[t]);
      for (int64_t j = 0; j < N; ++j) if (cht[j] > 0) g[j] += log(v[j]);
    }
  }
  /* rewards */
  int bad = 0;
  for (int64_t t = 0; t < T; ++t) {
    double r = 0;
    if (wd[t] > 0) {
      const double *K = Kr + t * Wp, *cr = ckr + t * Wp, *vw = v + st[t];
      double s = 0;
      for (int64_t k = 0; k < Wp; ++k) s += K[k] * cr[k] * vw[k];
      r = -u[t] * s;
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
  for (int64_t p = job->stride ? job->b0 : 0; p < (job->stride ? job->b1 : 1); ++p) {
    col_runs(job->start + p * job->stride, job->width + p * job->stride, T, N, runs, runs + N);
    for (int64_t j = 0; j < N; ++j) hmax = runs[N + j] > hmax ? runs[N + j] : hmax;
  }
  free(runs);
  const int64_t Hp = PAD8(hmax);
  const size_t doubles = 3 * T * Wp + 2 * N * Hp + T + N + (T + 2 * Hp) + (N + 2 * Wp);
  double *buf = (double *)malloc(sizeof(double) * doubles + sizeof(int64_t) * 2 * N);
  if (!buf) { job->bad = ORCA_NOMEM; return NULL; }
  for (int64_t p = job->b0; p < job->b1; ++p) tob_problem(job, p, buf, Wp, Hp);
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
  for (int i = 0; i < nt; ++i)
    jobs[i] = (tob_job){cost, start, width, out, B, T, N, stride, iters, B * i / nt,
                        B * (i + 1) / nt, reg, f64, 0};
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
