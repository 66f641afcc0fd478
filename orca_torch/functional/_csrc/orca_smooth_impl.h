/*
 * Smooth ORCA, forward and backward, for one real type and lane count (included by
 * orca_kernel.c with REAL, UINT, EXP_MASK, LW, SFILL, EXPF, LOG1PF, OUT_EXP and SSUF).
 *
 * With gamma > 0 every max(a, b) of the hard recursion becomes
 * lae(a, b) = gamma * log(exp(a / gamma) + exp(b / gamma)). The kernel works in units of
 * gamma: S = L / gamma, q[t][j] = cost[t][j] * (-1 / (tau * gamma)), so that
 *   S[t][0] = lae1(S[t-1][0], q[t][0]),  S[t][j] = lae1(S[t-1][j], S[t][j-1] + q[t][j]),
 * lae1(a, b) = max(a, b) + log1p(exp(-|a - b|)), and the log reward is
 * gamma * S[t][n-2] + cost[t][n-1] * (-1 / tau) (cost[t][0] * (-1 / tau) when n = 1): the
 * torch path's logcumsumexp column scans, read along the rows.
 *
 * Backward: d lae1(a, b) / da = exp(a - x) and / db = exp(b - x) (x = lae1(a, b)), the
 * soft-argmax weights. The forward keeps the state (row t0 - 1 of S) at the start of every
 * segment of K rows; the backward recomputes one segment at a time, keeping each cell's
 * weight (K rows of them in scratch: the exp of the recomputation gives it for a division),
 * then walks the segment in reverse with one carry per column. Saved memory: the
 * checkpoints, ceil(T / K) - 1 rows per lane (the first segment starts from -inf).
 */

#define SCAT_(a, b) a##b
#define SCAT(a, b) SCAT_(a, b)
#define SFN(name) SCAT(name, SSUF)

typedef struct {
  const REAL *cost;
  const int64_t *nlen, *tlen;
  REAL *out;  /* forward: (M, T) */
  REAL *ckpt; /* forward: [block][segment][N][LW] or NULL */
  const REAL *gin; /* backward: (M, T) */
  REAL *grad;      /* backward: (M, T, N) */
  int64_t M, T, N, K, b0, b1;
  REAL sq, sp, gamma; /* -1 / (tau gamma), -1 / tau, gamma */
  int want_exp, bad;
  int64_t *next; /* shared: the next block (blocks end at b1) */
} SFN(sm_job_);

typedef struct {
  int64_t nl[LW], tl[LW], off[LW], mrow[LW];
  int32_t nm2[LW];
  int lanes, uniform;
  int64_t nmax, tmax, tmin;
} SFN(sm_lanes_);

static void SFN(sm_setup_)(const SFN(sm_job_) *job, int64_t blk, SFN(sm_lanes_) *L) {
  const int64_t T = job->T, N = job->N, m0 = blk * LW;
  L->lanes = (int)((job->M - m0) < LW ? (job->M - m0) : LW);
  int64_t nmin = N;
  L->nmax = 1; L->tmax = 0; L->tmin = T;
  for (int w = 0; w < LW; ++w) {
    const int64_t m = m0 + (w < L->lanes ? w : L->lanes - 1);
    L->nl[w] = job->nlen ? job->nlen[m] : N;
    L->tl[w] = job->tlen ? job->tlen[m] : T;
    if (L->nl[w] > L->nmax) L->nmax = L->nl[w];
    if (L->nl[w] < nmin) nmin = L->nl[w];
    if (L->tl[w] > L->tmax) L->tmax = L->tl[w];
    if (L->tl[w] < L->tmin) L->tmin = L->tl[w];
    L->nm2[w] = (int32_t)(L->nl[w] - 2);
    L->off[w] = (m - m0) * T * N;
    L->mrow[w] = m;
  }
  L->uniform = nmin == L->nmax;
}

static inline REAL SFN(lae_)(REAL a, REAL b) {
  REAL hi = a > b ? a : b, lo = a > b ? b : a;
  /* both -inf (probabilities 0): lo - hi is NaN, and EXPF gives 0 for it: -inf */
  return hi + LOG1PF(EXPF(lo - hi));
}

/* lae_(a, b) (the same float operations, so the same value), also giving the soft-argmax
 * weight of b, *wb = d lae1(a, b) / db = exp(b - x): e / (1 + e) or 1 / (1 + e),
 * e = exp(lo - hi); the weight of a is 1 - *wb. */
static inline REAL SFN(lae_w_)(REAL a, REAL b, REAL *wb) {
  const REAL hi = a > b ? a : b, lo = a > b ? b : a, e = EXPF(lo - hi); /* NaN: 0 */
  const REAL r = (REAL)1 / ((REAL)1 + e);
  *wb = a > b ? e * r : r;
  return hi + LOG1PF(e);
}

/* q for row t of the block (scaled, 0 on padding) into tile; the last valid column's
 * cost * sp into last[]; returns nonzero if a valid entry is not finite, and marks in
 * poison[] the lanes with a NaN or +inf (a NaN or -inf cost: NaN rewards for that problem). */
static int SFN(sm_fill_)(const SFN(sm_job_) *job, const SFN(sm_lanes_) *L, int64_t blk, int64_t t,
                         REAL *tile, REAL *last, UINT *poison) {
  const int64_t T = job->T, N = job->N, m0 = blk * LW, nmax = L->nmax;
  SFILL(job->cost + (m0 * T + t) * N, L->off, nmax, tile);
  if (!(L->uniform && t < L->tmin)) {
    for (int w = 0; w < LW; ++w) {
      const int64_t n = t < L->tl[w] ? L->nl[w] : 0;
      for (int64_t j = n; j < nmax; ++j) tile[j * LW + w] = 0;
    }
  }
  UINT nonfinite = 0;
  for (int w = 0; w < LW; ++w) {
    REAL v = t < L->tl[w] ? job->cost[(L->mrow[w] * T + t) * N + L->nl[w] - 1] * job->sp : 0;
    UINT u;
    memcpy(&u, &v, sizeof u);
    nonfinite |= (UINT)((u & EXP_MASK) == EXP_MASK);
    last[w] = v;
  }
  for (int64_t k = 0; k < nmax * LW; ++k) {
    REAL v = tile[k] * job->sq;
    UINT u;
    memcpy(&u, &v, sizeof u);
    nonfinite |= (UINT)((u & EXP_MASK) == EXP_MASK);
    tile[k] = v;
  }
  if (nonfinite) { /* (rare) which lanes hold a NaN or +inf */
    for (int w = 0; w < LW; ++w) poison[w] |= (UINT)!(last[w] < (REAL)INFINITY);
    for (int64_t k = 0; k < nmax * LW; ++k) poison[k % LW] |= (UINT)!(tile[k] < (REAL)INFINITY);
  }
  return nonfinite != 0;
}

/* One row of S: a = row t-1 (state), out = row t (may alias a), q = scaled tile. */
static void SFN(sm_row_)(const SFN(sm_lanes_) *L, const REAL *a, REAL *out, const REAL *q, REAL *rec) {
  const int64_t nmax = L->nmax;
  REAL x[LW];
  for (int w = 0; w < LW; ++w) {
    x[w] = SFN(lae_)(a[w], q[w]);
    out[w] = x[w];
    rec[w] = x[w];
  }
  for (int64_t j = 1; j < nmax - 1; ++j) {
    const REAL *aj = a + j * LW, *qj = q + j * LW;
    REAL *oj = out + j * LW;
    for (int w = 0; w < LW; ++w) {
      x[w] = SFN(lae_)(aj[w], x[w] + qj[w]);
      oj[w] = x[w];
      rec[w] = (L->nm2[w] == (int32_t)j) ? x[w] : rec[w];
    }
  }
}

static void SFN(sm_fwd_block_)(SFN(sm_job_) *job, int64_t blk, REAL *state, REAL *tile) {
  const int64_t T = job->T, N = job->N, m0 = blk * LW, K = job->K;
  SFN(sm_lanes_) L;
  SFN(sm_setup_)(job, blk, &L);
  const int64_t nseg = (T + K - 1) / K;
  for (int64_t k = 0; k < N * LW; ++k) { state[k] = -INFINITY; tile[k] = 0; }
  int bad = 0;
  REAL last[LW], rec[LW];
  UINT poison[LW];
  for (int w = 0; w < LW; ++w) poison[w] = 0;
  for (int64_t t = 0; t < L.tmax; ++t) {
    if (job->ckpt && t % K == 0 && t > 0) /* segment 0 starts from -inf: not stored */
      memcpy(job->ckpt + ((blk * (nseg - 1) + t / K - 1) * N) * LW, state, sizeof(REAL) * N * LW);
    bad |= SFN(sm_fill_)(job, &L, blk, t, tile, last, poison);
    SFN(sm_row_)(&L, state, state, tile, rec);
    for (int w = 0; w < L.lanes; ++w) {
      REAL *o = job->out + (m0 + w) * T + t;
      if (t >= L.tl[w]) { *o = -INFINITY; continue; }
      *o = L.nl[w] == 1 ? last[w] : job->gamma * rec[w] + last[w];
      bad |= !(*o > -INFINITY && *o < INFINITY);
    }
  }
  for (int w = 0; w < L.lanes; ++w) {
    REAL *o = job->out + (m0 + w) * T;
    for (int64_t t = L.tmax; t < T; ++t) o[t] = -INFINITY;
    if (job->want_exp)
      for (int64_t t = 0; t < T; ++t) o[t] = OUT_EXP(o[t]);
    if (poison[w]) /* NaN rewards for this problem only */
      for (int64_t t = 0; t < L.tl[w]; ++t) o[t] = (REAL)NAN;
  }
  if (bad) job->bad = ORCA_NONFINITE;
}

static void *SFN(sm_fwd_worker_)(void *arg) {
  SFN(sm_job_) *job = (SFN(sm_job_) *)arg;
  REAL *buf = (REAL *)malloc(sizeof(REAL) * 2 * job->N * LW);
  if (!buf) { job->bad = ORCA_NOMEM; return NULL; }
  for (int64_t b; (b = take_next(job->next)) < job->b1;) SFN(sm_fwd_block_)(job, b, buf, buf + job->N * LW);
  free(buf);
  return NULL;
}

/* One row of S as sm_row_ (the same float operations, so the same values), also keeping
 * each cell's soft-argmax weight of the new input (lae_w_). */
static void SFN(sm_row_w_)(const SFN(sm_lanes_) *L, REAL *state, const REAL *q, REAL *wb) {
  const int64_t nmax = L->nmax;
  REAL x[LW];
  for (int w = 0; w < LW; ++w) {
    x[w] = SFN(lae_w_)(state[w], q[w], wb + w);
    state[w] = x[w];
  }
  for (int64_t j = 1; j < nmax - 1; ++j) {
    REAL *sj = state + j * LW, *wj = wb + j * LW;
    const REAL *qj = q + j * LW;
    for (int w = 0; w < LW; ++w) {
      x[w] = SFN(lae_w_)(sj[w], x[w] + qj[w], wj + w);
      sj[w] = x[w];
    }
  }
}

/* scratch: the running state (N x LW), the weights of a segment (K x N x LW), q (N x LW),
 * carry (N x LW), out tile (N x LW) */
static void SFN(sm_bwd_block_)(SFN(sm_job_) *job, int64_t blk, REAL *state, REAL *WB, REAL *q,
                               REAL *carry, REAL *otile) {
  const int64_t T = job->T, N = job->N, m0 = blk * LW, K = job->K, NW = N * LW;
  SFN(sm_lanes_) L;
  SFN(sm_setup_)(job, blk, &L);
  for (int w = L.lanes; w < LW; ++w) L.tl[w] = 0; /* replayed lanes: no gradient */
  int64_t tmax = 0;
  for (int w = 0; w < LW; ++w) if (L.tl[w] > tmax) tmax = L.tl[w];
  const int64_t nseg = (T + K - 1) / K, nmax = L.nmax;
  /* rows past every lane's length: -0.0, the sign the recursion gives a lane's rows between
   * its own length and tmax (0 * sq, sq < 0) and the torch path gives, so that the sign of
   * a padded step's zero gradient does not depend on the problems sharing its block */
  for (int w = 0; w < L.lanes; ++w)
    for (int64_t t = tmax; t < T; ++t) {
      REAL *gr = job->grad + ((m0 + w) * T + t) * N;
      for (int64_t j = 0; j < N; ++j) gr[j] = (REAL)-0.0;
    }
  for (int64_t k = 0; k < NW; ++k) carry[k] = 0;
  REAL last[LW], g[LW], dv[LW];
  for (int64_t s = (tmax + K - 1) / K - 1; s >= 0; --s) {
    const int64_t t0 = s * K, t1 = (t0 + K < tmax) ? t0 + K : tmax;
    if (s == 0) {
      for (int64_t k = 0; k < NW; ++k) state[k] = -INFINITY;
    } else {
      memcpy(state, job->ckpt + ((blk * (nseg - 1) + s - 1) * N) * LW, sizeof(REAL) * NW);
    }
    UINT poison[LW] = {0}; /* (the forward made these problems' rewards NaN) */
    for (int64_t t = t0; t < t1; ++t) { /* recompute the segment, keeping the weights */
      SFN(sm_fill_)(job, &L, blk, t, q, last, poison);
      SFN(sm_row_w_)(&L, state, q, WB + (t - t0) * NW);
    }
    for (int64_t t = t1 - 1; t >= t0; --t) {
      const REAL *wbt = WB + (t - t0) * NW;
      for (int w = 0; w < LW; ++w) {
        g[w] = t < L.tl[w] ? job->gin[(m0 + (w < L.lanes ? w : 0)) * T + t] : (REAL)0;
        dv[w] = L.uniform ? g[w] * job->gamma : (REAL)0;
      }
      for (int64_t j = nmax - 2; j >= 0; --j) {
        const REAL *wj = wbt + j * LW;
        REAL *cj = carry + j * LW, *oj = otile + j * LW;
        for (int w = 0; w < LW; ++w) {
          REAL e = (!L.uniform && L.nm2[w] == (int32_t)j) ? dv[w] + g[w] * job->gamma : dv[w];
          REAL G = cj[w] + e;
          REAL d = G * wj[w];
          cj[w] = G - d; /* G * (1 - wb): the weight of the previous row */
          oj[w] = d * job->sq;
          dv[w] = d;
        }
      }
      for (int64_t k = (nmax - 1) * LW; k < NW; ++k) otile[k] = 0;
      for (int w = 0; w < LW; ++w) otile[(L.nl[w] - 1) * LW + w] = g[w] * job->sp;
      SUNFILL(otile, job->grad + (m0 * T + t) * N, L.off, N, L.lanes);
    }
  }
}

static void *SFN(sm_bwd_worker_)(void *arg) {
  SFN(sm_job_) *job = (SFN(sm_job_) *)arg;
  const int64_t NW = job->N * LW;
  REAL *buf = (REAL *)malloc(sizeof(REAL) * (job->K + 4) * NW);
  if (!buf) { job->bad = ORCA_NOMEM; return NULL; }
  for (int64_t b; (b = take_next(job->next)) < job->b1;)
    SFN(sm_bwd_block_)(job, b, buf, buf + NW, buf + (job->K + 1) * NW, buf + (job->K + 2) * NW,
                       buf + (job->K + 3) * NW);
  free(buf);
  return NULL;
}

/* Forward: out (M, T) log rewards (rewards with want_exp); ckpt NULL or
 * ceil(M / LW) * (ceil(T / K) - 1) * N * LW values. */
int SFN(orca_smooth_fwd_)(const REAL *cost, int64_t M, int64_t T, int64_t N, const int64_t *nlen,
                          const int64_t *tlen, REAL tau, REAL gamma, REAL *out, REAL *ckpt, int64_t K,
                          int want_exp, int n_threads) {
  if (!sizes_ok(M, T, N) || K < 1 || !(tau > 0) || !(gamma > 0)) return ORCA_BADARG;
  if (!lengths_ok(nlen, M, N) || !lengths_ok(tlen, M, T)) return ORCA_BADARG;
  const int64_t blocks = (M + LW - 1) / LW;
  if (blocks == 0) return ORCA_OK;
  const int nt = clamp_threads(n_threads, blocks);
  SFN(sm_job_) jobs[MAX_THREADS];
  const REAL sp = (REAL)(-1.0 / (double)tau), sq = (REAL)(-1.0 / ((double)tau * (double)gamma));
  int64_t next = 0;
  for (int i = 0; i < nt; ++i)
    jobs[i] = (SFN(sm_job_)){cost, nlen, tlen, out, ckpt, NULL, NULL, M, T, N, K,
                             0, blocks, sq, sp, gamma, want_exp, 0, &next};
  run_threads(SFN(sm_fwd_worker_), jobs, sizeof jobs[0], nt);
  int bad = 0;
  for (int i = 0; i < nt; ++i) if (jobs[i].bad > bad) bad = jobs[i].bad;
  return bad;
}

/* Backward: gin (M, T) gradient of the log rewards -> grad (M, T, N) of the cost. */
int SFN(orca_smooth_bwd_)(const REAL *cost, int64_t M, int64_t T, int64_t N, const int64_t *nlen,
                          const int64_t *tlen, REAL tau, REAL gamma, const REAL *ckpt, int64_t K,
                          const REAL *gin, REAL *grad, int n_threads) {
  if (!sizes_ok(M, T, N) || K < 1 || !(tau > 0) || !(gamma > 0) || (!ckpt && K < T))
    return ORCA_BADARG;
  if (!lengths_ok(nlen, M, N) || !lengths_ok(tlen, M, T)) return ORCA_BADARG;
  const int64_t blocks = (M + LW - 1) / LW;
  if (blocks == 0) return ORCA_OK;
  const int nt = clamp_threads(n_threads, blocks);
  SFN(sm_job_) jobs[MAX_THREADS];
  const REAL sp = (REAL)(-1.0 / (double)tau), sq = (REAL)(-1.0 / ((double)tau * (double)gamma));
  int64_t next = 0;
  for (int i = 0; i < nt; ++i)
    jobs[i] = (SFN(sm_job_)){cost, nlen, tlen, NULL, (REAL *)ckpt, gin, grad, M, T, N, K,
                             0, blocks, sq, sp, gamma, 0, 0, &next};
  run_threads(SFN(sm_bwd_worker_), jobs, sizeof jobs[0], nt);
  int bad = 0;
  for (int i = 0; i < nt; ++i) if (jobs[i].bad > bad) bad = jobs[i].bad;
  return bad;
}

#ifdef SWAVE
/* The scaled costs of diagonals [d0, d1) skewed, qd[(d - d0) * W + j] = q[d - j][j] (cells of
 * rows [0, tl) only), so that a diagonal's cells are read contiguously. */
static void SFN(sm_skew_)(const REAL *cost, int64_t N, int64_t tl, int64_t W, REAL sq,
                          int64_t d0, int64_t d1, REAL *qd) {
  for (int64_t d = d0; d < d1; ++d) {
    const int64_t jlo = d - tl + 1 > 0 ? d - tl + 1 : 0, jhi = d < W - 1 ? d : W - 1;
    REAL *q = qd + (d - d0) * W;
    for (int64_t j = jlo; j <= jhi; ++j) q[j] = cost[(d - j) * N + j] * sq;
  }
}

/* Diagonals [d0, d1) of S, from the column buffers pa (even diagonals) / pb (odd), each
 * with [-1] = 0 (column 0's term from "column -1"); q skewed as sm_skew_ from d0. With wt
 * (not NULL) each cell's soft-argmax weight of the new input, wt[(d - d0) * W + j], as
 * sm_row_w_ gives it. The last column's value of each diagonal that has one goes to
 * lastS[t] (row t = d - W + 1). */
#ifdef SWAVE_VEC
__attribute__((unused)) /* the kernels use sm_diags_v_; benchmarks/smooth_wave_parts times both */
#endif
static void SFN(sm_diags_)(int64_t tl, int64_t W, int64_t d0, int64_t d1, REAL *pa, REAL *pb,
                           const REAL *qd, REAL *wt, REAL *lastS) {
  for (int64_t d = d0; d < d1; ++d) {
    const int64_t jlo = d - tl + 1 > 0 ? d - tl + 1 : 0, jhi = d < W - 1 ? d : W - 1;
    const REAL *prev = (d & 1) ? pa : pb;
    REAL *cur = (d & 1) ? pb : pa;
    const REAL *q = qd + (d - d0) * W;
    if (wt) {
      REAL *wd = wt + (d - d0) * W;
      for (int64_t j = jlo; j <= jhi; ++j)
        cur[j] = SFN(lae_w_)(prev[j], prev[j - 1] + q[j], wd + j);
    } else {
      for (int64_t j = jlo; j <= jhi; ++j) cur[j] = SFN(lae_)(prev[j], prev[j - 1] + q[j]);
    }
    if (jhi == W - 1 && lastS) lastS[d - (W - 1)] = cur[W - 1];
  }
}

#ifdef SWAVE_VEC
/* ------------------------------------------------------------------------------------
 * The diagonals in explicit vectors (float32 with AVX2 and FMA, 512 bits with AVX-512).
 * The compiler's loop over a diagonal reads prev[j - 1] one element off the vectors the
 * previous diagonal just stored: the load spans two stores, store-to-load forwarding fails,
 * and the chain of diagonals waits for it (about 18% of the diagonals' time). Here each
 * chunk of VL columns is loaded where it was stored and the shifted operand is made in
 * registers (the chunk and the one below it, one lane across). Per cell the same float
 * operations as lae_ / lae_w_ (orca_expf0_neg and orca_log1pf step by step, fused where
 * they fuse), so the same bits as the lane kernels; only lanes outside the diagonal's
 * cells differ (those of rows >= tl are never read by a cell of the problem, those above
 * row 0 stay -inf, as q is 0 there).
 * ------------------------------------------------------------------------------------ */
#if defined(__AVX512F__)
#define VL 16
typedef __m512 vf_;
typedef __mmask16 vm_;
#define V1(x) _mm512_set1_ps(x)
#define VADD _mm512_add_ps
#define VSUB _mm512_sub_ps
#define VMUL _mm512_mul_ps
#define VDIV _mm512_div_ps
#define VFMA _mm512_fmadd_ps
#define VMAX _mm512_max_ps
#define VMIN _mm512_min_ps
#define VGT(a, b) _mm512_cmp_ps_mask((a), (b), _CMP_GT_OQ)
#define VGE(a, b) _mm512_cmp_ps_mask((a), (b), _CMP_GE_OQ)
#define VSEL(m, a, b) _mm512_mask_blend_ps((m), (b), (a)) /* m ? a : b */
#define VMULZ(m, a, b) _mm512_maskz_mul_ps((m), (a), (b))       /* m ? a * b : 0 */
#define VMULIF(m, a, b) _mm512_mask_mul_ps((a), (m), (a), (b))  /* m ? a * b : a */
#define VADDIF(m, a, b) _mm512_mask_add_ps((a), (m), (a), (b))  /* m ? a + b : a */
#define VLOAD _mm512_load_ps
#define VSTORE _mm512_store_ps
/* (k + 127) << 23 with k = bits(kf) - 0x4B400000, as the scalar code (one wrapping add) */
#define VSCALE(kf)                                                                            \
  _mm512_castsi512_ps(_mm512_slli_epi32(                                                      \
      _mm512_add_epi32(_mm512_castps_si512(kf), _mm512_set1_epi32(127 - 0x4B400000)), 23))
/* r[k] = k ? v[k - 1] : below[VL - 1] */
#define VSHIFT(v, below) _mm512_castsi512_ps(_mm512_alignr_epi32(                            \
    _mm512_castps_si512(v), _mm512_castps_si512(below), VL - 1))
typedef __mmask16 vk_;
static inline vk_ vkeep_(int64_t lo, int64_t hi) { /* lanes lo..hi (clipped to 0..VL-1) */
  const uint32_t a = lo > 0 ? (uint32_t)lo : 0, b = hi < VL - 1 ? (uint32_t)hi : VL - 1;
  return (vk_)(((2u << b) - 1u) & ~((1u << a) - 1u));
}
#define VLOADZ(p, k) _mm512_maskz_loadu_ps((k), (p))
#define VSTOREK(p, k, v) _mm512_mask_storeu_ps((p), (k), (v))
#else
#define VL 8
typedef __m256 vf_;
typedef __m256 vm_;
#define V1(x) _mm256_set1_ps(x)
#define VADD _mm256_add_ps
#define VSUB _mm256_sub_ps
#define VMUL _mm256_mul_ps
#define VDIV _mm256_div_ps
#define VFMA _mm256_fmadd_ps
#define VMAX _mm256_max_ps
#define VMIN _mm256_min_ps
#define VGT(a, b) _mm256_cmp_ps((a), (b), _CMP_GT_OQ)
#define VGE(a, b) _mm256_cmp_ps((a), (b), _CMP_GE_OQ)
#define VSEL(m, a, b) _mm256_blendv_ps((b), (a), (m))
#define VMULZ(m, a, b) _mm256_and_ps((m), _mm256_mul_ps((a), (b)))
#define VMULIF(m, a, b) _mm256_blendv_ps((a), _mm256_mul_ps((a), (b)), (m))
#define VADDIF(m, a, b) _mm256_blendv_ps((a), _mm256_add_ps((a), (b)), (m))
#define VLOAD _mm256_load_ps
#define VSTORE _mm256_store_ps
#define VSCALE(kf)                                                                            \
  _mm256_castsi256_ps(_mm256_slli_epi32(                                                      \
      _mm256_add_epi32(_mm256_castps_si256(kf), _mm256_set1_epi32(127 - 0x4B400000)), 23))
static inline vf_ vshift_(vf_ v, vf_ below) {
  const __m256i rot = _mm256_setr_epi32(7, 0, 1, 2, 3, 4, 5, 6);
  return _mm256_blend_ps(_mm256_permutevar8x32_ps(v, rot), _mm256_permutevar8x32_ps(below, rot), 1);
}
#define VSHIFT vshift_
typedef __m256i vk_;
static inline vk_ vkeep_(int64_t lo, int64_t hi) {
  const __m256i idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  const __m256i a = _mm256_set1_epi32((int32_t)(lo > -1 ? lo : -1) - 1);
  const __m256i b = _mm256_set1_epi32((int32_t)(hi < VL ? hi : VL) + 1);
  return _mm256_and_si256(_mm256_cmpgt_epi32(idx, a), _mm256_cmpgt_epi32(b, idx));
}
#define VLOADZ(p, k) _mm256_maskload_ps((p), (k))
#define VSTOREK(p, k, v) _mm256_maskstore_ps((p), (k), (v))
#endif

/* orca_expf0_neg, lane by lane. Its clamp of x to >= -87.3 goes: below it (and for NaN)
 * the result is 0 by the last select whatever the polynomial gave, and the clamp changes
 * nothing else. */
static inline vf_ vexpf0_neg_(vf_ x) {
  const vf_ lo = V1(-87.3f), shifter = V1(12582912.0f);
  vf_ kf = VADD(VMUL(x, V1(1.44269504f)), shifter);
  const vf_ s = VSCALE(kf);
  kf = VSUB(kf, shifter);
  vf_ r = VFMA(kf, V1(-0.693145752f), x);
  r = VFMA(kf, V1(-1.42860677e-6f), r);
  const vf_ r2 = VMUL(r, r), r4 = VMUL(r2, r2);
  const vf_ p01 = VADD(r, V1(1.0f)), p23 = VFMA(r, V1(1.0f / 6.0f), V1(0.5f));
  const vf_ p45 = VFMA(r, V1(1.0f / 120.0f), V1(1.0f / 24.0f));
  const vf_ p67 = VFMA(r, V1(1.0f / 5040.0f), V1(1.0f / 720.0f));
  const vf_ p = VFMA(r4, VFMA(r2, p67, p45), VFMA(r2, p23, p01));
  return VMULZ(VGE(x, lo), p, s); /* !(x >= lo) ? 0 : p * s */
}

/* orca_log1pf, lane by lane */
static inline vf_ vlog1pf_(vf_ y) {
  const vf_ one = V1(1.0f), w = VADD(one, y);
  const vf_ corr = VMUL(VSUB(y, VSUB(w, one)), VFMA(w, V1(-0.5f), V1(1.5f)));
  const vm_ big = VGT(w, V1(1.41421356f));
  const vf_ m = VMULIF(big, w, V1(0.5f));
  const vf_ z = VDIV(VSUB(m, one), VADD(m, one)), z2 = VMUL(z, z), z4 = VMUL(z2, z2);
  const vf_ s01 = VFMA(z2, V1(1.0f / 3.0f), one), s23 = VFMA(z2, V1(1.0f / 7.0f), V1(1.0f / 5.0f));
  const vf_ s = VFMA(z4, VFMA(z4, V1(1.0f / 9.0f), s23), s01);
  vf_ lg = VMUL(VMUL(V1(2.0f), z), s);
  lg = VADDIF(big, lg, V1(0.693147181f));
  return VADD(lg, corr);
}

/* lae_(a, b), and with wb (not NULL) lae_w_'s weight of b. max(a, b) is a > b ? a : b and
 * min(b, a) is b < a ? b : a, i.e. a > b ? b : a, NaN and the sign of zero included. */
static inline vf_ vlae_(vf_ a, vf_ b, vf_ *wb) {
  const vf_ hi = VMAX(a, b), lo = VMIN(b, a), e = vexpf0_neg_(VSUB(lo, hi));
  if (wb) {
    const vf_ r = VDIV(V1(1.0f), VADD(V1(1.0f), e));
    *wb = VSEL(VGT(a, b), VMUL(e, r), r);
  }
  return VADD(hi, vlog1pf_(e));
}

/* sm_diags_ in vectors: pa / pb hold round_up(W, VL) columns each, aligned to a vector
 * (sm_cols_); q and wt rows W apart as there (read and written on the diagonal's cells
 * only). Diagonals and cells as sm_diags_, the same values. */
static void SFN(sm_diags_v_)(int64_t tl, int64_t W, int64_t d0, int64_t d1, REAL *pa, REAL *pb,
                             const REAL *qd, REAL *wt, REAL *lastS) {
  for (int64_t d = d0; d < d1; ++d) {
    const int64_t jlo = d - tl + 1 > 0 ? d - tl + 1 : 0, jhi = d < W - 1 ? d : W - 1;
    const REAL *prev = (d & 1) ? pa : pb;
    REAL *cur = (d & 1) ? pb : pa;
    const REAL *q = qd + (d - d0) * W;
    const int64_t c0 = jlo / VL * VL;
    vf_ below = c0 ? VLOAD(prev + c0 - VL) : V1(0.0f); /* column -1: 0 */
    for (int64_t c = c0; c <= jhi; c += VL) {
      const vk_ keep = vkeep_(jlo - c, jhi - c);
      const vf_ pv = VLOAD(prev + c), b = VADD(VSHIFT(pv, below), VLOADZ(q + c, keep));
      vf_ wb;
      VSTORE(cur + c, vlae_(pv, b, wt ? &wb : NULL));
      if (wt) VSTOREK(wt + (d - d0) * W + c, keep, wb);
      below = pv;
    }
    if (jhi == W - 1 && lastS) lastS[d - (W - 1)] = cur[W - 1];
  }
}
#undef VL
#undef V1
#undef VADD
#undef VSUB
#undef VMUL
#undef VDIV
#undef VFMA
#undef VMAX
#undef VMIN
#undef VGT
#undef VGE
#undef VSEL
#undef VMULZ
#undef VMULIF
#undef VADDIF
#undef VLOAD
#undef VSTORE
#undef VSCALE
#undef VSHIFT
#undef VLOADZ
#undef VSTOREK
#endif

#ifdef SWAVE_VEC
#define SM_DIAGS SFN(sm_diags_v_)
#else
#define SM_DIAGS SFN(sm_diags_)
#endif

/* The two column buffers of the diagonal kernels, pa and pb (W columns each, [-1] = 0, -inf
 * elsewhere; round_up(W, 16) columns aligned to 64 bytes, as sm_diags_v_ reads them), then
 * `extra` more values at *rest (aligned; zeroed if `zero`). The block to free, or NULL. */
static REAL *SFN(sm_cols_)(int64_t W, int64_t extra, int zero, REAL **pa, REAL **pb,
                           REAL **rest) {
  const int64_t Wp = (W + 15) / 16 * 16;
  void *p = NULL;
  if (posix_memalign(&p, 64, sizeof(REAL) * (size_t)(2 * (Wp + 16) + extra))) return NULL;
  REAL *b = (REAL *)p;
  *pa = b + 16;
  *pb = *pa + Wp + 16;
  *rest = *pb + Wp;
  (*pa)[-1] = (*pb)[-1] = 0;
  for (int64_t j = 0; j < Wp; ++j) (*pa)[j] = (*pb)[j] = -INFINITY;
  if (zero) memset(*rest, 0, sizeof(REAL) * (size_t)extra);
  return b;
}

/* Forward of ONE problem by anti-diagonals, for a lone rollout (which would fill one lane
 * of a lane block and leave the rest of each vector empty). Cell (t, j) of S reads (t-1, j)
 * and (t, j-1), both on diagonal t+j-1, so the cells of a diagonal are independent: they
 * are the vector's lanes here. prev[j] / cur[j] hold diagonal d-1 / d by column; prev[-1] is
 * 0, which makes column 0's lae1(S[t-1][0], q[t][0]) the general cell's (0 + q = q); cells
 * above row 0 read -inf, as the lane kernels' initial state. Per cell the same float
 * operations as sm_row_ (the same values). Lengths tl <= T, nl <= N (row stride N); rows
 * from tl get -inf (0 with want_exp).
 *
 * With ck (not NULL: the forward of a gradient) it also keeps what orca_smooth_bwd_wave_
 * needs: the column buffer of diagonal s * K - 1, ck[(s - 1) * W ...], for s = 1 ..
 * ceil(D / K) - 1 (D = tl + W - 1 diagonals, W = nl - 1). Keeping, it hands no case to the
 * lane kernels itself (a non-finite scaled cost, a demo of one frame or much longer than
 * the rollout, no memory): it returns ORCA_FALLBACK, having written nothing, and the caller
 * runs the lane kernels with their checkpoints. Without, a non-finite scaled cost goes to
 * the lane kernel (which marks the problem as it marks any). ORCA_NONFINITE: non-finite
 * rewards. */
static int SFN(sm_wave_)(const REAL *cost, int64_t T, int64_t N, int64_t tl, int64_t nl,
                         REAL tau, REAL gamma, REAL *out, int want_exp, REAL *ck, int64_t K) {
  if (!sizes_ok(1, T, N) || tl < 1 || tl > T || nl < 1 || nl > N || !(tau > 0) || !(gamma > 0))
    return ORCA_BADARG;
  const REAL sp = (REAL)(-1.0 / (double)tau), sq = (REAL)(-1.0 / ((double)tau * (double)gamma));
  UINT nonfinite = 0;
  for (int64_t t = 0; t < tl; ++t) {
    const REAL *c = cost + t * N;
    for (int64_t j = 0; j < nl; ++j) {
      REAL v = c[j] * sq;
      UINT u;
      memcpy(&u, &v, sizeof u);
      nonfinite |= (UINT)((u & EXP_MASK) == EXP_MASK);
    }
    REAL v = c[nl - 1] * sp;
    UINT u;
    memcpy(&u, &v, sizeof u);
    nonfinite |= (UINT)((u & EXP_MASK) == EXP_MASK);
  }
  const int64_t W = nl - 1; /* columns of S (the last demo frame enters through `last`) */
  /* the skewed copy holds (tl + W - 1) x W values for tl x W cells: beyond 4x (a demo much
   * longer than the rollout) the lane kernel does it */
  const int wide = W > 3 * tl + 64;
  if (ck && (nonfinite || W == 0 || wide)) return ORCA_FALLBACK;
  if (ck && K < 1) return ORCA_BADARG;
  if (nonfinite || (W > 0 && wide)) {
    int64_t n1 = nl, t1 = tl;
    return SFN(orca_smooth_fwd_)(cost, 1, T, N, &n1, &t1, tau, gamma, out, NULL, T, want_exp, 1);
  }
  int bad = 0;
  if (W == 0) {
    for (int64_t t = 0; t < tl; ++t) out[t] = cost[t * N] * sp;
  } else {
    const int64_t D = tl + W - 1, seg = ck && K < D ? K : D;
    REAL *pa, *pb, *qd, *buf = SFN(sm_cols_)(W, seg * W, 0, &pa, &pb, &qd);
    if (!buf && ck) return ORCA_FALLBACK;
    if (!buf) { /* the lane kernel needs far less */
      int64_t n1 = nl, t1 = tl;
      return SFN(orca_smooth_fwd_)(cost, 1, T, N, &n1, &t1, tau, gamma, out, NULL, T, want_exp,
                                   1);
    }
    for (int64_t d0 = 0; d0 < D; d0 += seg) { /* segments of K diagonals, or all at once */
      const int64_t d1 = d0 + seg < D ? d0 + seg : D;
      if (ck && d0 > 0) /* the buffer diagonal d0 - 1 wrote */
        memcpy(ck + (d0 / seg - 1) * W, ((d0 - 1) & 1) ? pb : pa, sizeof(REAL) * W);
      SFN(sm_skew_)(cost, N, tl, W, sq, d0, d1, qd);
      SM_DIAGS(tl, W, d0, d1, pa, pb, qd, NULL, out);
    }
    free(buf);
    for (int64_t t = 0; t < tl; ++t) out[t] = gamma * out[t] + cost[t * N + nl - 1] * sp;
  }
  for (int64_t t = 0; t < tl; ++t) bad |= !(out[t] > -INFINITY && out[t] < INFINITY);
  for (int64_t t = tl; t < T; ++t) out[t] = -INFINITY;
  if (want_exp)
    for (int64_t t = 0; t < T; ++t) out[t] = OUT_EXP(out[t]);
  return bad ? ORCA_NONFINITE : ORCA_OK;
}

int SFN(orca_smooth_fwd_wave_)(const REAL *cost, int64_t T, int64_t N, int64_t tl, int64_t nl,
                               REAL tau, REAL gamma, REAL *out, int want_exp) {
  return SFN(sm_wave_)(cost, T, N, tl, nl, tau, gamma, out, want_exp, NULL, 0);
}

/* orca_smooth_fwd_wave_ without lengths: the common call's entry (fewer arguments through
 * ctypes, which costs about 0.1 us an argument) */
int SFN(orca_smooth_fwd_one_)(const REAL *cost, int64_t T, int64_t N, REAL tau, REAL gamma,
                              REAL *out, int want_exp) {
  return SFN(sm_wave_)(cost, T, N, T, N, tau, gamma, out, want_exp, NULL, 0);
}

/* The forward of ONE problem for a gradient (log rewards), keeping in ck the checkpoints
 * orca_smooth_bwd_wave_ needs: (ceil(D / K) - 1) * W values, D = tl + W - 1, W = nl - 1.
 * ORCA_FALLBACK: this case is the lane kernels'. */
int SFN(orca_smooth_fwd_wave_keep_)(const REAL *cost, int64_t T, int64_t N, int64_t tl,
                                    int64_t nl, REAL tau, REAL gamma, REAL *out, REAL *ck,
                                    int64_t K) {
  if (!ck || K < 1) return ORCA_BADARG;
  return SFN(sm_wave_)(cost, T, N, tl, nl, tau, gamma, out, 0, ck, K);
}

/* Backward of ONE problem from its keeping forward's checkpoints: gin (T) the gradient of
 * the log rewards -> grad (T, N). Segments of K diagonals in reverse: each is recomputed
 * from its checkpoint keeping the cells' weights, then walked back diagonal by diagonal.
 * Cell (t, j) gathers G = ga[t+1][j] + (gb[t][j+1], or gin[t] * gamma in the last column
 * of S), both on diagonal d+1, and passes on gb = G * wb (to column j-1; dL/dq) and
 * ga = G - gb (to row t-1): sm_bwd_block_'s float operations in its order, so its values
 * and signs of zero; rows from tl get -0.0, columns from nl +0.0. */
int SFN(orca_smooth_bwd_wave_)(const REAL *cost, int64_t T, int64_t N, int64_t tl, int64_t nl,
                               REAL tau, REAL gamma, const REAL *ck, int64_t K, const REAL *gin,
                               REAL *grad) {
  if (!sizes_ok(1, T, N) || tl < 1 || tl > T || nl < 2 || nl > N || !(tau > 0) ||
      !(gamma > 0) || K < 1)
    return ORCA_BADARG;
  const REAL sp = (REAL)(-1.0 / (double)tau), sq = (REAL)(-1.0 / ((double)tau * (double)gamma));
  const int64_t W = nl - 1, D = tl + W - 1, seg = K < D ? K : D;
  if (!ck && seg < D) return ORCA_BADARG;
  /* the column buffers (sm_cols_), ga and gb of two diagonals (4 x (W + 1), zeros; gb[W]:
   * nothing right of the last column; what no cell wrote is +0, the lane kernel's first
   * carry), a segment's weights and skewed costs (2 x seg x W) */
  REAL *pa, *pb, *gbuf, *buf = SFN(sm_cols_)(W, 4 * (W + 1) + 2 * seg * W, 1, &pa, &pb, &gbuf);
  if (!buf) return ORCA_NOMEM;
  REAL *wt = gbuf + 4 * (W + 1), *qd = wt + seg * W;
  for (int64_t t = 0; t < tl; ++t) {
    REAL *gr = grad + t * N;
    for (int64_t j = W; j < N; ++j) gr[j] = 0;
    gr[nl - 1] = gin[t] * sp;
  }
  for (int64_t t = tl; t < T; ++t)
    for (int64_t j = 0; j < N; ++j) grad[t * N + j] = (REAL)-0.0;
  for (int64_t d0 = ((D - 1) / seg) * seg; d0 >= 0; d0 -= seg) {
    const int64_t d1 = d0 + seg < D ? d0 + seg : D;
    /* the state before the segment: the checkpoint (diagonal d0 - 1's buffer) or the start;
     * the other buffer -inf (each cell it is read at was written first, or never is) */
    REAL *pv = ((d0 - 1) & 1) ? pb : pa, *pc = ((d0 - 1) & 1) ? pa : pb;
    pa[-1] = pb[-1] = 0;
    for (int64_t j = 0; j < W; ++j) pc[j] = -INFINITY;
    if (d0 == 0) for (int64_t j = 0; j < W; ++j) pv[j] = -INFINITY;
    else memcpy(pv, ck + (d0 / seg - 1) * W, sizeof(REAL) * W);
    SFN(sm_skew_)(cost, N, tl, W, sq, d0, d1, qd);
    SM_DIAGS(tl, W, d0, d1, pa, pb, qd, wt, NULL);
    for (int64_t d = d1 - 1; d >= d0; --d) {
      const int64_t jlo = d - tl + 1 > 0 ? d - tl + 1 : 0, jhi = d < W - 1 ? d : W - 1;
      const REAL *ga_n = gbuf + ((d & 1) ? 0 : 2) * (W + 1), *gb_n = ga_n + (W + 1);
      REAL *ga = gbuf + ((d & 1) ? 2 : 0) * (W + 1), *gb = ga + (W + 1);
      const REAL *wd = wt + (d - d0) * W;
      int64_t j = jhi;
      if (jhi == W - 1) { /* the last column of S: the reward's own term */
        const int64_t t = d - j;
        const REAL G = ga_n[j] + gin[t] * gamma, dd = G * wd[j];
        ga[j] = G - dd;
        gb[j] = dd;
        grad[t * N + j] = dd * sq;
        --j;
      }
      for (; j >= jlo; --j) {
        const REAL G = ga_n[j] + gb_n[j + 1], dd = G * wd[j];
        ga[j] = G - dd;
        gb[j] = dd;
        grad[(d - j) * N + j] = dd * sq;
      }
    }
  }
  free(buf);
  return ORCA_OK;
}
#endif
