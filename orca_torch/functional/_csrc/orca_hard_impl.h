/*
 * Hard ORCA, forward and backward, for one real type (included by orca_kernel.c with REAL,
 * UINT, EXP_MASK, W, FILL, OUT_EXP and SUF defined).
 *
 * For one problem, p[t][j] = cost[t][j] * scale (scale = -1 / tau) and
 *   L[t][0] = max(L[t-1][0], p[t][0]),  L[t][j] = max(L[t-1][j], L[t][j-1] + p[t][j])
 * for j <= n-2 (L[-1][.] = -inf); the log reward is L[t][n-2] + p[t][n-1] (p[t][0] if n = 1).
 * A problem whose valid p holds a NaN or +inf (a NaN or -inf cost) gets NaN at all its valid
 * steps, whatever the recursion made of it; -inf (a +inf cost) is a probability 0 and goes
 * through the recursion as in the torch scan. The return value 1 reports any non-finite
 * valid p or result, for the error of the value checks.
 * Each max keeps the new value on ties, as torch.cummax does (a later index wins), so the
 * forward values and the backward's choice of which input receives the gradient are those
 * of the torch column scan.
 *
 * Layouts of the same recursion (two here, with choices for the backward; a lone rollout's
 * forward also by anti-diagonals, hw_fwd_one_ below, and, float32 on AVX2, by strips of
 * 32 rows, orca_strip_f32.h):
 * - lanes: W problems in lockstep (a block); row t of the W problems is transposed into an
 *   (N, W) tile and the j loop updates W lanes at once (vectorised). Choices: one bit per
 *   cell, a 32-bit word per (block, t, j).
 * - rows: one problem alone, R rows at a time, skewed by one column per row (row r works on
 *   column s - r at step s), so that R independent dependency chains overlap instead of one
 *   latency-bound chain. No lanes to fill: small batches and single rollouts pay only for
 *   their own cells. Choices: one byte per cell.
 * All do the same float operations, so their results are identical.
 *
 * The backward walks the rows in reverse with one carry per column: the gradient reaching
 * L[t][j] goes to the new input (L[t][j-1] + p[t][j]) if it won at (t, j), else to L[t-1][j].
 */

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define FN(name) CAT(name, SUF)
#define ROWS_R 12

/* ------------------------------------------------------------------ lanes, forward */
typedef struct {
  const REAL *cost;
  const int64_t *nlen, *tlen;
  REAL *out;
  uint32_t *ch; /* bits, [block][t][j], or NULL */
  int64_t M, T, N, b0, b1;
  REAL scale;
  int want_exp, bad;
  int64_t *next; /* shared: the next block to do (blocks end at b1) */
} FN(hl_job_);

static void FN(exp_row_)(REAL *o, int64_t T) {
  for (int64_t t = 0; t < T; ++t) o[t] = OUT_EXP(o[t]);
}

static void FN(hl_fwd_block_)(FN(hl_job_) *job, int64_t blk, REAL *prev, REAL *tile) {
  const int64_t T = job->T, N = job->N, m0 = blk * W;
  int64_t nl[W], tl[W], off[W];
  int32_t nm2[W];
  const int lanes = (int)((job->M - m0) < W ? (job->M - m0) : W);
  int64_t nmax = 1, tmax = 0, nmin = N, tmin = T;
  /* unused lanes (past the last problem) replay the last problem: no masking needed */
  for (int w = 0; w < W; ++w) {
    const int64_t m = m0 + (w < lanes ? w : lanes - 1);
    nl[w] = job->nlen ? job->nlen[m] : N;
    tl[w] = job->tlen ? job->tlen[m] : T;
    if (nl[w] > nmax) nmax = nl[w];
    if (nl[w] < nmin) nmin = nl[w];
    if (tl[w] > tmax) tmax = tl[w];
    if (tl[w] < tmin) tmin = tl[w];
    nm2[w] = (int32_t)(nl[w] - 2);
    off[w] = (int64_t)(w < lanes ? w : lanes - 1) * T * N;
  }
  const int uniform = (nmin == nmax);
  for (int64_t k = 0; k < N * W; ++k) { prev[k] = -INFINITY; tile[k] = 0; }
  int bad_lane = 0;
  UINT poison[W]; /* per lane: a valid log probability was NaN or +inf */
  for (int w = 0; w < W; ++w) poison[w] = 0;
  for (int64_t t = 0; t < tmax; ++t) {
    FILL(job->cost + (m0 * T + t) * N, off, nmax, tile);
    if (!(uniform && t < tmin)) { /* zero the padding and the rows past a lane's end */
      for (int w = 0; w < W; ++w) {
        const int64_t n = t < tl[w] ? nl[w] : 0;
        for (int64_t j = n; j < nmax; ++j) tile[j * W + w] = 0;
      }
    }
    /* scale, and test for NaN/inf on the bit patterns (OR reductions: they vectorise);
     * per lane, NaN or +inf (-inf is a probability 0: well defined) */
    UINT nonfinite = 0;
    for (int64_t k = 0; k < nmax * W; ++k) {
      REAL v = tile[k] * job->scale;
      UINT u;
      memcpy(&u, &v, sizeof u);
      nonfinite |= (UINT)((u & EXP_MASK) == EXP_MASK);
      tile[k] = v;
    }
    if (nonfinite) { /* (rare) which lanes hold a NaN or +inf */
      bad_lane = 1;
      for (int64_t k = 0; k < nmax * W; ++k) poison[k % W] |= (UINT)!(tile[k] < (REAL)INFINITY);
    }
    uint32_t *chrow = job->ch ? job->ch + (blk * T + t) * N : NULL;
    REAL x[W], rec[W];
    uint32_t bits = 0;
    for (int w = 0; w < W; ++w) {
      REAL p = tile[w], q = prev[w];
      int nw = !(q > p);
      x[w] = nw ? p : q;
      prev[w] = x[w];
      rec[w] = x[w];
      bits |= (uint32_t)nw << w;
    }
    if (chrow) chrow[0] = bits;
    if (uniform) {
      for (int64_t j = 1; j < nmax - 1; ++j) {
        REAL *pj = prev + j * W;
        const REAL *tj = tile + j * W;
        bits = 0;
        for (int w = 0; w < W; ++w) {
          REAL v = x[w] + tj[w];
          int nw = !(pj[w] > v);
          x[w] = nw ? v : pj[w];
          pj[w] = x[w];
          bits |= (uint32_t)nw << w;
        }
        if (chrow) chrow[j] = bits;
      }
      for (int w = 0; w < W; ++w) rec[w] = x[w];
    } else {
      for (int64_t j = 1; j < nmax - 1; ++j) {
        REAL *pj = prev + j * W;
        const REAL *tj = tile + j * W;
        bits = 0;
        for (int w = 0; w < W; ++w) {
          REAL v = x[w] + tj[w];
          int nw = !(pj[w] > v);
          x[w] = nw ? v : pj[w];
          pj[w] = x[w];
          rec[w] = (nm2[w] == (int32_t)j) ? x[w] : rec[w];
          bits |= (uint32_t)nw << w;
        }
        if (chrow) chrow[j] = bits;
      }
    }
    for (int w = 0; w < lanes; ++w) {
      REAL *o = job->out + (m0 + w) * T + t;
      if (t >= tl[w]) { *o = -INFINITY; continue; }
      REAL last = tile[(nl[w] - 1) * W + w];
      *o = nl[w] == 1 ? last : rec[w] + last;
      bad_lane |= !(*o > -INFINITY && *o < INFINITY); /* an overflow of the sums */
    }
  }
  for (int w = 0; w < lanes; ++w) {
    REAL *o = job->out + (m0 + w) * T;
    for (int64_t t = tmax; t < T; ++t) o[t] = -INFINITY;
    if (job->want_exp) FN(exp_row_)(o, T);
    if (poison[w]) /* NaN rewards for this problem only: its valid steps, whatever the max */
      for (int64_t t = 0; t < tl[w]; ++t) o[t] = (REAL)NAN;
  }
  if (bad_lane) job->bad = ORCA_NONFINITE;
}

static void *FN(hl_fwd_worker_)(void *arg) {
  FN(hl_job_) *job = (FN(hl_job_) *)arg;
  REAL *buf = (REAL *)malloc(sizeof(REAL) * 2 * job->N * W);
  if (!buf) { job->bad = ORCA_NOMEM; return NULL; }
  for (int64_t b; (b = take_next(job->next)) < job->b1;) FN(hl_fwd_block_)(job, b, buf, buf + job->N * W);
  free(buf);
  return NULL;
}

/* ------------------------------------------------------------------ lanes, backward */
typedef struct {
  const REAL *gin; /* (M, T) gradient of the log rewards */
  const int64_t *nlen, *tlen;
  const uint32_t *ch;
  REAL *grad; /* (M, T, N) */
  int64_t M, T, N, b0, b1;
  REAL scale;
  int bad;
  int64_t *next;
} FN(hlb_job_);

static void FN(hl_bwd_block_)(FN(hlb_job_) *job, int64_t blk, REAL *carry, REAL *tile) {
  const int64_t T = job->T, N = job->N, m0 = blk * W;
  int64_t nl[W], tl[W], off[W];
  int32_t nm2[W];
  const int lanes = (int)((job->M - m0) < W ? (job->M - m0) : W);
  int64_t nmax = 1, nmin = N, tmax = 0;
  for (int w = 0; w < W; ++w) off[w] = (int64_t)w * T * N;
  for (int w = 0; w < W; ++w) {
    const int64_t m = m0 + (w < lanes ? w : lanes - 1);
    nl[w] = job->nlen ? job->nlen[m] : N;
    tl[w] = w < lanes ? (job->tlen ? job->tlen[m] : T) : 0; /* replayed lanes: no gradient */
    if (nl[w] > nmax) nmax = nl[w];
    if (nl[w] < nmin) nmin = nl[w];
    if (tl[w] > tmax) tmax = tl[w];
    nm2[w] = (int32_t)(nl[w] - 2);
  }
  const int uniform = (nmin == nmax);
  for (int64_t k = 0; k < N * W; ++k) carry[k] = 0;
  for (int64_t t = T - 1; t >= 0; --t) {
    if (t >= tmax) {
      for (int w = 0; w < lanes; ++w) memset(job->grad + ((m0 + w) * T + t) * N, 0, sizeof(REAL) * N);
      continue;
    }
    REAL g[W], dv[W];
    for (int w = 0; w < W; ++w) g[w] = t < tl[w] ? job->gin[(m0 + w) * T + t] : (REAL)0;
    const uint32_t *chrow = job->ch + (blk * T + t) * N;
    if (uniform) {
      for (int w = 0; w < W; ++w) dv[w] = g[w];
      for (int64_t j = nmax - 2; j >= 0; --j) {
        const uint32_t bits = chrow[j];
        REAL *cj = carry + j * W, *oj = tile + j * W;
        for (int w = 0; w < W; ++w) {
          REAL G = cj[w] + dv[w];
          int nw = (int)((bits >> w) & 1u);
          REAL d = nw ? G : (REAL)0;
          cj[w] = nw ? (REAL)0 : G;
          oj[w] = d * job->scale;
          dv[w] = d;
        }
      }
    } else {
      for (int w = 0; w < W; ++w) dv[w] = 0;
      for (int64_t j = nmax - 2; j >= 0; --j) {
        const uint32_t bits = chrow[j];
        REAL *cj = carry + j * W, *oj = tile + j * W;
        for (int w = 0; w < W; ++w) {
          REAL e = nm2[w] == (int32_t)j ? dv[w] + g[w] : dv[w];
          REAL G = cj[w] + e;
          int nw = (int)((bits >> w) & 1u);
          REAL d = nw ? G : (REAL)0;
          cj[w] = nw ? (REAL)0 : G;
          oj[w] = d * job->scale;
          dv[w] = d;
        }
      }
    }
    for (int64_t k = (nmax - 1) * W; k < N * W; ++k) tile[k] = 0;
    for (int w = 0; w < W; ++w) tile[(nl[w] - 1) * W + w] = g[w] * job->scale;
    UNFILL(tile, job->grad + (m0 * T + t) * N, off, N, lanes);
  }
}

static void *FN(hl_bwd_worker_)(void *arg) {
  FN(hlb_job_) *job = (FN(hlb_job_) *)arg;
  REAL *buf = (REAL *)malloc(sizeof(REAL) * 2 * job->N * W);
  if (!buf) { job->bad = ORCA_NOMEM; return NULL; }
  for (int64_t b; (b = take_next(job->next)) < job->b1;) FN(hl_bwd_block_)(job, b, buf, buf + job->N * W);
  free(buf);
  return NULL;
}

/* ------------------------------------------------------------------ rows, forward */
typedef struct {
  const REAL *cost;
  const int64_t *nlen, *tlen;
  REAL *out;
  uint8_t *ch; /* bytes, [m][t][j] (m counted from p0), or NULL */
  int64_t T, N, p0, p1;
  REAL scale;
  int want_exp, bad;
  int64_t *next; /* shared: the next problem (from p0, up to p1) */
} FN(hr_job_);

/* One problem (C: T x N, n valid columns, m valid rows). prev: n scratch values. */
static int FN(hr_fwd_one_)(const REAL *C, int64_t T, int64_t N, int64_t n, int64_t m, REAL scale,
                           REAL *prev, REAL *out, uint8_t *ch, int want_exp) {
  int bad = 0;
  UINT poison = 0; /* a valid log probability was NaN or +inf */
  for (int64_t t = 0; t < m; ++t) {
    const REAL *c = C + t * N;
    UINT nonfinite = 0;
    for (int64_t j = 0; j < n; ++j) {
      REAL v = c[j] * scale;
      UINT u;
      memcpy(&u, &v, sizeof u);
      nonfinite |= (UINT)((u & EXP_MASK) == EXP_MASK);
    }
    if (nonfinite) { /* (rare) a NaN or +inf, or only -inf */
      bad = 1;
      for (int64_t j = 0; j < n; ++j) poison |= (UINT)!(c[j] * scale < (REAL)INFINITY);
    }
  }
  const int64_t na = n - 1; /* accumulated columns */
  if (na == 0) {
    for (int64_t t = 0; t < m; ++t) out[t] = C[t * N] * scale;
  } else {
    for (int64_t j = 0; j < na; ++j) prev[j] = -INFINITY;
    int64_t t0 = 0;
    if (na >= ROWS_R + 2) {
      for (; t0 < m; t0 += ROWS_R) {
        const int rows = (int)(m - t0 < ROWS_R ? m - t0 : ROWS_R);
        const REAL *cb = C + t0 * N;
        uint8_t *hb = ch ? ch + t0 * N : NULL;
        REAL x[ROWS_R] = {0};
        /* the skewed strip: step s, row r at column j = s - r; rows descending so that row
         * r still sees row r-1's value of the previous step (its "up" at column j). The
         * guarded form handles the strip's first and last steps and a short last strip. */
#define HR_CELL(r)                                                                         \
  do {                                                                                     \
    const int64_t j = s - (r);                                                             \
    if ((r) < rows && j >= 0 && j < na) {                                                  \
      const REAL p = cb[(r) * N + j] * scale;                                              \
      const REAL up = (r) == 0 ? prev[j] : x[(r) == 0 ? 0 : (r) - 1];                      \
      const REAL v = j == 0 ? p : x[r] + p;                                                \
      x[r] = up > v ? up : v; /* ties keep the new value */                                \
      if (hb) hb[(r) * N + j] = (uint8_t)(x[r] == v);                                      \
      if ((r) == rows - 1) prev[j] = x[r];                                                 \
      if (j == na - 1) out[t0 + (r)] = x[r] + cb[(r) * N + n - 1] * scale;                 \
    }                                                                                      \
  } while (0)
/* a full strip: every row exists, so only the column range is tested */
#define HR_CELL_FULL(r)                                                                    \
  do {                                                                                     \
    const int64_t j = s - (r);                                                             \
    if (j >= 0 && j < na) {                                                                \
      const REAL p = cb[(r) * N + j] * scale;                                              \
      const REAL up = (r) == 0 ? prev[j] : x[(r) == 0 ? 0 : (r) - 1];                      \
      const REAL v = j == 0 ? p : x[r] + p;                                                \
      x[r] = up > v ? up : v;                                                              \
      if (hb) hb[(r) * N + j] = (uint8_t)(x[r] == v);                                      \
      if ((r) == ROWS_R - 1) prev[j] = x[r];                                               \
      if (j == na - 1) out[t0 + (r)] = x[r] + cb[(r) * N + n - 1] * scale;                 \
    }                                                                                      \
  } while (0)
        int64_t s = 0;
        const int64_t fast_end = rows == ROWS_R ? na - 1 : 0;
        for (; s < ROWS_R && s < fast_end; ++s) {
#pragma GCC unroll 16
          for (int r = ROWS_R - 1; r >= 0; --r) HR_CELL_FULL(r);
        }
        for (; s < fast_end; ++s) { /* every row inside its columns: no guards */
          if (hb) {
#pragma GCC unroll 16
            for (int r = ROWS_R - 1; r >= 0; --r) {
              const int64_t j = s - r;
              const REAL p = cb[r * N + j] * scale;
              const REAL up = r == 0 ? prev[j] : x[r == 0 ? 0 : r - 1];
              const REAL v = x[r] + p;
              x[r] = up > v ? up : v;
              hb[r * N + j] = (uint8_t)(x[r] == v);
              if (r == ROWS_R - 1) prev[j] = x[r];
            }
          } else {
#pragma GCC unroll 16
            for (int r = ROWS_R - 1; r >= 0; --r) {
              const int64_t j = s - r;
              const REAL p = cb[r * N + j] * scale;
              const REAL up = r == 0 ? prev[j] : x[r == 0 ? 0 : r - 1];
              const REAL v = x[r] + p;
              x[r] = up > v ? up : v;
              if (r == ROWS_R - 1) prev[j] = x[r];
            }
          }
        }
        if (rows == ROWS_R) {
          for (; s < na + ROWS_R - 1; ++s) {
#pragma GCC unroll 16
            for (int r = ROWS_R - 1; r >= 0; --r) HR_CELL_FULL(r);
          }
        } else {
          for (; s < na + rows - 1; ++s) {
#pragma GCC unroll 16
            for (int r = ROWS_R - 1; r >= 0; --r) HR_CELL(r);
          }
        }
#undef HR_CELL
#undef HR_CELL_FULL
      }
    }
    for (; t0 < m; ++t0) { /* few columns: the rows one at a time */
      const REAL *c = C + t0 * N;
      uint8_t *h = ch ? ch + t0 * N : NULL;
      REAL p = c[0] * scale, q = prev[0];
      int nw = !(q > p);
      REAL x = nw ? p : q;
      prev[0] = x;
      if (h) h[0] = (uint8_t)nw;
      for (int64_t j = 1; j < na; ++j) {
        REAL v = x + c[j] * scale;
        q = prev[j];
        nw = !(q > v);
        x = nw ? v : q;
        prev[j] = x;
        if (h) h[j] = (uint8_t)nw;
      }
      out[t0] = x + c[n - 1] * scale;
    }
  }
  for (int64_t t = 0; t < m; ++t) bad |= !(out[t] > -INFINITY && out[t] < INFINITY);
  for (int64_t t = m; t < T; ++t) out[t] = -INFINITY;
  if (want_exp) FN(exp_row_)(out, T);
  if (poison)
    for (int64_t t = 0; t < m; ++t) out[t] = (REAL)NAN;
  return bad;
}

/* out[0, m) holds the log rewards: report a non-finite one, pad, and exp if asked */
static int FN(hw_finish_)(REAL *out, int64_t T, int64_t m, int want_exp) {
  int bad = 0;
  for (int64_t t = 0; t < m; ++t) bad |= !(out[t] > -INFINITY && out[t] < INFINITY);
  for (int64_t t = m; t < T; ++t) out[t] = -INFINITY;
  if (want_exp) FN(exp_row_)(out, T);
  return bad;
}

/* The forward of ONE problem by anti-diagonals (no choices kept): cell (t, j) reads
 * (t-1, j) and (t, j-1), both on diagonal t+j-1, so a diagonal's cells are independent and
 * are the vector's lanes (the row layout above overlaps 12 scalar chains instead). The same
 * float operations per cell as the row layout (column 0 takes p itself, ties keep the new
 * value), so the same values. The costs are first skewed, qd[d * na + j] = p[d - j][j], so
 * that a diagonal is read contiguously. Returns -1 where the row layout must do it (a
 * non-finite p, one demo column, or no memory), else the row layout's return value. */
static int FN(hw_fwd_one_)(const REAL *C, int64_t T, int64_t N, int64_t n, int64_t m,
                           REAL scale, REAL *out, int want_exp) {
  const int64_t na = n - 1;
#ifdef HW_STRIP
  /* float32 on AVX2: the strip layout (orca_strip_f32.h), same values; below 16 rows most
   * of its 32 lanes would idle */
  if (na >= 1 && m >= 16 && HW_STRIP(C, N, n, m, scale, out) == 0)
    return FN(hw_finish_)(out, T, m, want_exp);
#endif
  /* the skewed copy holds (m + na - 1) x na values for m x na cells: beyond 4x (a demo much
   * longer than the rollout) the row layout does it */
  if (na < 1 || na > 3 * m + 64) return -1;
  UINT nonfinite = 0;
  for (int64_t t = 0; t < m; ++t) {
    const REAL *c = C + t * N;
    for (int64_t j = 0; j < n; ++j) {
      REAL v = c[j] * scale;
      UINT u;
      memcpy(&u, &v, sizeof u);
      nonfinite |= (UINT)((u & EXP_MASK) == EXP_MASK);
    }
  }
  if (nonfinite) return -1;
  const int64_t D = m + na - 1;
  REAL *buf = (REAL *)malloc(sizeof(REAL) * (2 * na + D * na));
  if (!buf) return -1;
  REAL *pa = buf, *pb = buf + na, *qd = buf + 2 * na;
  for (int64_t j = 0; j < na; ++j) pa[j] = pb[j] = -INFINITY;
  for (int64_t t = 0; t < m; ++t) {
    const REAL *c = C + t * N;
    REAL *q = qd + t * na; /* q[j * (na + 1)] = qd[(t + j) * na + j] */
    for (int64_t j = 0; j < na; ++j) q[j * (na + 1)] = c[j] * scale;
  }
  for (int64_t d = 0; d < D; ++d) {
    const int64_t jlo = d - m + 1 > 0 ? d - m + 1 : 0, jhi = d < na - 1 ? d : na - 1;
    const REAL *prev = (d & 1) ? pa : pb;
    REAL *cur = (d & 1) ? pb : pa;
    const REAL *q = qd + d * na;
    int64_t j = jlo;
    if (j == 0) { /* column 0: max(L[t-1][0], p[t][0]) */
      const REAL up = prev[0], v = q[0];
      cur[0] = up > v ? up : v;
      j = 1;
    }
    for (; j <= jhi; ++j) {
      const REAL up = prev[j], v = prev[j - 1] + q[j];
      cur[j] = up > v ? up : v; /* ties keep the new value */
    }
    if (jhi == na - 1) {
      const int64_t t = d - (na - 1);
      out[t] = cur[na - 1] + C[t * N + n - 1] * scale;
    }
  }
  free(buf);
  return FN(hw_finish_)(out, T, m, want_exp);
}

static void *FN(hr_fwd_worker_)(void *arg) {
  FN(hr_job_) *job = (FN(hr_job_) *)arg;
  const int64_t T = job->T, N = job->N;
  REAL *prev = (REAL *)malloc(sizeof(REAL) * N);
  if (!prev) { job->bad = ORCA_NOMEM; return NULL; }
  for (int64_t p; (p = take_next(job->next)) < job->p1;) {
    const int64_t n = job->nlen ? job->nlen[p] : N, m = job->tlen ? job->tlen[p] : T;
    uint8_t *h = job->ch ? job->ch + (p - job->p0) * T * N : NULL;
    if (FN(hr_fwd_one_)(job->cost + p * T * N, T, N, n, m, job->scale, prev, job->out + p * T, h,
                        job->want_exp))
      job->bad = ORCA_NONFINITE;
  }
  free(prev);
  return NULL;
}

/* ------------------------------------------------------------------ rows, backward */
typedef struct {
  const REAL *gin;
  const int64_t *nlen, *tlen;
  const uint8_t *ch;
  REAL *grad;
  int64_t T, N, p0, p1;
  REAL scale;
  int bad;
  int64_t *next;
} FN(hrb_job_);

static void FN(hr_bwd_one_)(const REAL *gin, int64_t T, int64_t N, int64_t n, int64_t m, REAL scale,
                            const uint8_t *ch, REAL *carry, REAL *grad) {
  const int64_t na = n - 1;
  for (int64_t j = 0; j < na; ++j) carry[j] = 0;
  for (int64_t t = T - 1; t >= 0; --t) {
    REAL *gr = grad + t * N;
    if (t >= m) { memset(gr, 0, sizeof(REAL) * N); continue; }
    const REAL g = gin[t];
    const uint8_t *h = ch + t * N;
    REAL dv = g;
    for (int64_t j = na - 1; j >= 0; --j) {
      REAL G = carry[j] + dv;
      int nw = h[j];
      REAL d = nw ? G : (REAL)0;
      carry[j] = nw ? (REAL)0 : G;
      gr[j] = d * scale;
      dv = d;
    }
    gr[n - 1] = g * scale;
    for (int64_t j = n; j < N; ++j) gr[j] = 0;
  }
}

static void *FN(hr_bwd_worker_)(void *arg) {
  FN(hrb_job_) *job = (FN(hrb_job_) *)arg;
  const int64_t T = job->T, N = job->N;
  REAL *carry = (REAL *)malloc(sizeof(REAL) * N);
  if (!carry) { job->bad = ORCA_NOMEM; return NULL; }
  for (int64_t p; (p = take_next(job->next)) < job->p1;) {
    const int64_t n = job->nlen ? job->nlen[p] : N, m = job->tlen ? job->tlen[p] : T;
    FN(hr_bwd_one_)(job->gin + p * T, T, N, n, m, job->scale, job->ch + (p - job->p0) * T * N, carry,
                    job->grad + p * T * N);
  }
  free(carry);
  return NULL;
}

/* ------------------------------------------------------------------ entry points
 * orca_hard_fwd: problems [0, lane_end) in blocks of W (lane_end a multiple of W), the rest
 * one by one. choices: NULL, or a buffer of lane_end / W * T * N 32-bit words followed by
 * (M - lane_end) * T * N bytes. Log rewards (or rewards with want_exp) to out (M, T);
 * padded steps get -inf (0 with want_exp). */
int FN(orca_hard_fwd_)(const REAL *cost, int64_t M, int64_t T, int64_t N, const int64_t *nlen,
                       const int64_t *tlen, REAL scale, REAL *out, void *choices, int64_t lane_end,
                       int want_exp, int n_threads) {
  if (!sizes_ok(M, T, N) || lane_end < 0 || lane_end > M || lane_end % W) return ORCA_BADARG;
  if (!lengths_ok(nlen, M, N) || !lengths_ok(tlen, M, T)) return ORCA_BADARG;
  int bad = 0;
  const int64_t blocks = lane_end / W;
  if (blocks > 0) {
    const int nt = clamp_threads(n_threads, blocks);
    FN(hl_job_) jobs[MAX_THREADS];
    int64_t next = 0;
    for (int i = 0; i < nt; ++i)
      jobs[i] = (FN(hl_job_)){cost, nlen, tlen, out, (uint32_t *)choices, M, T, N,
                              0, blocks, scale, want_exp, 0, &next};
    run_threads(FN(hl_fwd_worker_), jobs, sizeof jobs[0], nt);
    for (int i = 0; i < nt; ++i) if (jobs[i].bad > bad) bad = jobs[i].bad;
  }
  const int64_t rest = M - lane_end;
  if (rest == 1 && !choices) { /* a lone rollout's forward: by strips or anti-diagonals */
    const int64_t n = nlen ? nlen[lane_end] : N, m = tlen ? tlen[lane_end] : T;
    const int rc = FN(hw_fwd_one_)(cost + lane_end * T * N, T, N, n, m, scale,
                                   out + lane_end * T, want_exp);
    if (rc >= 0) return rc > bad ? rc : bad;
  }
  if (rest > 0) {
    uint8_t *ch = choices ? (uint8_t *)choices + blocks * T * N * 4 : NULL;
    const int nt = clamp_threads(n_threads, rest);
    FN(hr_job_) jobs[MAX_THREADS];
    int64_t next = lane_end;
    for (int i = 0; i < nt; ++i)
      jobs[i] = (FN(hr_job_)){cost, nlen, tlen, out, ch, T, N, lane_end, M, scale, want_exp, 0,
                              &next};
    run_threads(FN(hr_fwd_worker_), jobs, sizeof jobs[0], nt);
    for (int i = 0; i < nt; ++i) if (jobs[i].bad > bad) bad = jobs[i].bad;
  }
  return bad;
}

/* orca_hard_fwd_one: orca_hard_fwd of one problem without lengths or choices, the single
 * rollout's common call, with half the arguments (each costs the Python caller ~80 ns). */
int FN(orca_hard_fwd_one_)(const REAL *cost, int64_t T, int64_t N, REAL scale, REAL *out,
                           int want_exp) {
  return FN(orca_hard_fwd_)(cost, 1, T, N, NULL, NULL, scale, out, NULL, 0, want_exp, 1);
}

/* orca_hard_bwd: gin (M, T) gradient of the log rewards -> grad (M, T, N) of the cost. */
int FN(orca_hard_bwd_)(const REAL *gin, int64_t M, int64_t T, int64_t N, const int64_t *nlen,
                       const int64_t *tlen, REAL scale, const void *choices, int64_t lane_end,
                       REAL *grad, int n_threads) {
  if (!sizes_ok(M, T, N) || lane_end < 0 || lane_end > M || lane_end % W) return ORCA_BADARG;
  if (!lengths_ok(nlen, M, N) || !lengths_ok(tlen, M, T)) return ORCA_BADARG;
  int bad = 0;
  const int64_t blocks = lane_end / W;
  if (blocks > 0) {
    const int nt = clamp_threads(n_threads, blocks);
    FN(hlb_job_) jobs[MAX_THREADS];
    int64_t next = 0;
    for (int i = 0; i < nt; ++i)
      jobs[i] = (FN(hlb_job_)){gin, nlen, tlen, (const uint32_t *)choices, grad, M, T, N,
                               0, blocks, scale, 0, &next};
    run_threads(FN(hl_bwd_worker_), jobs, sizeof jobs[0], nt);
    for (int i = 0; i < nt; ++i) if (jobs[i].bad > bad) bad = jobs[i].bad;
  }
  const int64_t rest = M - lane_end;
  if (rest > 0) {
    const uint8_t *ch = (const uint8_t *)choices + blocks * T * N * 4;
    const int nt = clamp_threads(n_threads, rest);
    FN(hrb_job_) jobs[MAX_THREADS];
    int64_t next = lane_end;
    for (int i = 0; i < nt; ++i)
      jobs[i] = (FN(hrb_job_)){gin, nlen, tlen, ch, grad, T, N, lane_end, M, scale, 0, &next};
    run_threads(FN(hr_bwd_worker_), jobs, sizeof jobs[0], nt);
    for (int i = 0; i < nt; ++i) if (jobs[i].bad > bad) bad = jobs[i].bad;
  }
  return bad;
}
