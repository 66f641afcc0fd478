/*
 * The C kernels behind orca_rewards (hard and smooth, forward and backward) and dtw_rewards
 * on CPU, batched over independent problems. No Python or torch headers: loaded with ctypes.
 *
 * ORCA: see orca_hard_impl.h (the exact recursion, lane blocks and skewed rows) and
 * orca_smooth_impl.h (the log-sum-exp variant). Only adds and maxes are used by the hard
 * variant, in the input precision, as in the torch column scan, so that both give the same
 * bits. Kernels report (return value 1) a NaN or inf among the valid entries of -cost / tau;
 * every length is checked against its dimension before any memory is touched (return 3).
 */
#include "common.h"

/* Tiles: tile[j * LANES + w] = row_w[j], i.e. row t of LANES problems transposed (fill),
 * and back (unfill, for the gradient rows). This is the kernels' main memory work; with AVX
 * it is done in 8x8 (float) or 4x4 (double) blocks by register shuffles instead of one
 * scalar access per element. Rows are base + off[w]. Unfill writes only the first `lanes`
 * rows (the others belong to no problem). */
#define W32 32
#define W64 16

#if defined(__AVX__)
#include <immintrin.h>
static inline void tr8_ps(__m256 a[8]) {
  __m256 t0 = _mm256_unpacklo_ps(a[0], a[1]), t1 = _mm256_unpackhi_ps(a[0], a[1]);
  __m256 t2 = _mm256_unpacklo_ps(a[2], a[3]), t3 = _mm256_unpackhi_ps(a[2], a[3]);
  __m256 t4 = _mm256_unpacklo_ps(a[4], a[5]), t5 = _mm256_unpackhi_ps(a[4], a[5]);
  __m256 t6 = _mm256_unpacklo_ps(a[6], a[7]), t7 = _mm256_unpackhi_ps(a[6], a[7]);
  __m256 s0 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(1, 0, 1, 0));
  __m256 s1 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(3, 2, 3, 2));
  __m256 s2 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(1, 0, 1, 0));
  __m256 s3 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(3, 2, 3, 2));
  __m256 s4 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(1, 0, 1, 0));
  __m256 s5 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(3, 2, 3, 2));
  __m256 s6 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(1, 0, 1, 0));
  __m256 s7 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(3, 2, 3, 2));
  a[0] = _mm256_permute2f128_ps(s0, s4, 0x20);
  a[1] = _mm256_permute2f128_ps(s1, s5, 0x20);
  a[2] = _mm256_permute2f128_ps(s2, s6, 0x20);
  a[3] = _mm256_permute2f128_ps(s3, s7, 0x20);
  a[4] = _mm256_permute2f128_ps(s0, s4, 0x31);
  a[5] = _mm256_permute2f128_ps(s1, s5, 0x31);
  a[6] = _mm256_permute2f128_ps(s2, s6, 0x31);
  a[7] = _mm256_permute2f128_ps(s3, s7, 0x31);
}
static inline void tr4_pd(__m256d a[4]) {
  __m256d t0 = _mm256_unpacklo_pd(a[0], a[1]), t1 = _mm256_unpackhi_pd(a[0], a[1]);
  __m256d t2 = _mm256_unpacklo_pd(a[2], a[3]), t3 = _mm256_unpackhi_pd(a[2], a[3]);
  a[0] = _mm256_permute2f128_pd(t0, t2, 0x20);
  a[1] = _mm256_permute2f128_pd(t1, t3, 0x20);
  a[2] = _mm256_permute2f128_pd(t0, t2, 0x31);
  a[3] = _mm256_permute2f128_pd(t1, t3, 0x31);
}
#define DEFINE_TILES(FILL, UNFILL, REAL, LANES, B, VEC, LOAD, STORE, TR)                     \
  static void FILL(const REAL *base, const int64_t *off, int64_t nmax, REAL *tile) {         \
    const int64_t nb = nmax & ~(int64_t)(B - 1);                                             \
    for (int g = 0; g < LANES; g += B) {                                                     \
      const REAL *r[B];                                                                      \
      for (int k = 0; k < B; ++k) r[k] = base + off[g + k];                                  \
      for (int64_t j = 0; j < nb; j += B) {                                                  \
        VEC a[B];                                                                            \
        for (int k = 0; k < B; ++k) a[k] = LOAD(r[k] + j);                                   \
        TR(a);                                                                               \
        for (int i = 0; i < B; ++i) STORE(tile + (j + i) * LANES + g, a[i]);                 \
      }                                                                                      \
      for (int k = 0; k < B; ++k)                                                            \
        for (int64_t j = nb; j < nmax; ++j) tile[j * LANES + g + k] = r[k][j];               \
    }                                                                                        \
  }                                                                                          \
  static void UNFILL(const REAL *tile, REAL *base, const int64_t *off, int64_t ncols,        \
                     int lanes) {                                                            \
    if (lanes < LANES) {                                                                     \
      for (int w = 0; w < lanes; ++w)                                                        \
        for (int64_t j = 0; j < ncols; ++j) base[off[w] + j] = tile[j * LANES + w];          \
      return;                                                                                \
    }                                                                                        \
    const int64_t nb = ncols & ~(int64_t)(B - 1);                                            \
    for (int g = 0; g < LANES; g += B) {                                                     \
      REAL *r[B];                                                                            \
      for (int k = 0; k < B; ++k) r[k] = base + off[g + k];                                  \
      for (int64_t j = 0; j < nb; j += B) {                                                  \
        VEC a[B];                                                                            \
        for (int i = 0; i < B; ++i) a[i] = LOAD(tile + (j + i) * LANES + g);                 \
        TR(a);                                                                               \
        for (int k = 0; k < B; ++k) STORE(r[k] + j, a[k]);                                   \
      }                                                                                      \
      for (int k = 0; k < B; ++k)                                                            \
        for (int64_t j = nb; j < ncols; ++j) r[k][j] = tile[j * LANES + g + k];              \
    }                                                                                        \
  }
#define TILES_F32(FILL, UNFILL, LANES) \
  DEFINE_TILES(FILL, UNFILL, float, LANES, 8, __m256, _mm256_loadu_ps, _mm256_storeu_ps, tr8_ps)
#define TILES_F64(FILL, UNFILL, LANES) \
  DEFINE_TILES(FILL, UNFILL, double, LANES, 4, __m256d, _mm256_loadu_pd, _mm256_storeu_pd, tr4_pd)
#else
#define DEFINE_SCALAR_TILES(FILL, UNFILL, REAL, LANES)                                       \
  static void FILL(const REAL *base, const int64_t *off, int64_t nmax, REAL *tile) {         \
    for (int w = 0; w < LANES; ++w)                                                          \
      for (int64_t j = 0; j < nmax; ++j) tile[j * LANES + w] = base[off[w] + j];             \
  }                                                                                          \
  static void UNFILL(const REAL *tile, REAL *base, const int64_t *off, int64_t ncols,        \
                     int lanes) {                                                            \
    for (int w = 0; w < lanes; ++w)                                                          \
      for (int64_t j = 0; j < ncols; ++j) base[off[w] + j] = tile[j * LANES + w];            \
  }
#define TILES_F32(FILL, UNFILL, LANES) DEFINE_SCALAR_TILES(FILL, UNFILL, float, LANES)
#define TILES_F64(FILL, UNFILL, LANES) DEFINE_SCALAR_TILES(FILL, UNFILL, double, LANES)
#endif

/* lane counts: the hard kernels use W32 / W64, the smooth ones SW32 / SW64 (wider: each
 * step is a long exp/log1p dependency chain, so more independent lanes hide its latency)
 * and the narrow blocks of small batches 8 / 4 */
#if defined(__AVX512F__)
#define SW32 64
#else /* AVX2 and narrower: 4 ymm a step instead of 8 (fewer live registers), 5-10% faster */
#define SW32 32
#endif
#define SW64 32
TILES_F32(fill_f32, unfill_f32, W32)
TILES_F32(fill_f32_s, unfill_f32_s, SW32)
TILES_F32(fill_f32_w8, unfill_f32_w8, 8)
TILES_F64(fill_f64, unfill_f64, W64)
TILES_F64(fill_f64_s, unfill_f64_s, SW64)
TILES_F64(fill_f64_w4, unfill_f64_w4, 4)

#if defined(__AVX2__)
#include "orca_strip_f32.h" /* hs_fwd_f32: one float32 problem by strips of 32 rows */
#endif

#define EXP_OUT_F32(x) ((float)orca_exp((double)(x)))
#define EXP_OUT_F64(x) orca_exp(x)

/* The smooth kernels are compute bound (an exp and a log1p per cell): where the machine has
 * AVX-512, 512-bit vectors make them ~25% faster, while the memory-bound hard kernels are
 * not (GCC chooses 256 bits by default on such machines). */
#if defined(__AVX512F__) && defined(__GNUC__) && !defined(__clang__)
#define SMOOTH_WIDE_BEGIN _Pragma("GCC push_options") _Pragma("GCC target(\"prefer-vector-width=512\")")
#define SMOOTH_WIDE_END _Pragma("GCC pop_options")
#else
#define SMOOTH_WIDE_BEGIN
#define SMOOTH_WIDE_END
#endif

/* float32: lane blocks of 32 */
#define REAL float
#define UINT uint32_t
#define EXP_MASK 0x7f800000u
#define W W32
#define FILL fill_f32
#define UNFILL unfill_f32
#define OUT_EXP EXP_OUT_F32
#define SUF f32
#if defined(__AVX2__)
#define HW_STRIP hs_fwd_f32
#endif
#include "orca_hard_impl.h"
#undef HW_STRIP
#undef W
#undef FILL
#undef UNFILL
#undef SUF
#define LW SW32
#define SFILL fill_f32_s
#define SUNFILL unfill_f32_s
#define EXPF orca_expf0_neg /* of lo - hi <= 0; NaN (of -inf - -inf) -> 0 */
#define LOG1PF orca_log1pf
#define SSUF f32
SMOOTH_WIDE_BEGIN
#include "orca_smooth_impl.h"
SMOOTH_WIDE_END
#undef LW
#undef SFILL
#undef SUNFILL
#undef SSUF
#define LW 8
#define SFILL fill_f32_w8
#define SUNFILL unfill_f32_w8
#define SSUF f32_small
#define SWAVE /* and the one-problem diagonal kernel: orca_smooth_fwd_wave_f32_small */
#if defined(__AVX2__) && defined(__FMA__)
#define SWAVE_VEC /* its diagonals in explicit vectors (sm_diags_v_) */
#define ORCA_SWAVE_VEC_F32 1 /* (which benchmarks/smooth_wave_parts.py asks) */
#endif
SMOOTH_WIDE_BEGIN
#include "orca_smooth_impl.h"
SMOOTH_WIDE_END
#undef SWAVE
#undef SWAVE_VEC
#undef SM_DIAGS
#undef LW
#undef SFILL
#undef SUNFILL
#undef SSUF
#undef EXPF
#undef LOG1PF
#undef OUT_EXP
#undef REAL
#undef UINT
#undef EXP_MASK

/* float64: lane blocks of 16 */
#define REAL double
#define UINT uint64_t
#define EXP_MASK 0x7ff0000000000000ull
#define W W64
#define FILL fill_f64
#define UNFILL unfill_f64
#define OUT_EXP EXP_OUT_F64
#define SUF f64
#include "orca_hard_impl.h"
#undef W
#undef FILL
#undef UNFILL
#undef SUF
#define LW SW64
#define SFILL fill_f64_s
#define SUNFILL unfill_f64_s
#define EXPF orca_exp0_neg /* of lo - hi <= 0; NaN -> 0 */
#define LOG1PF orca_log1p
#define SSUF f64
SMOOTH_WIDE_BEGIN
#include "orca_smooth_impl.h"
SMOOTH_WIDE_END
#undef LW
#undef SFILL
#undef SUNFILL
#undef SSUF
#define LW 4
#define SFILL fill_f64_w4
#define SUNFILL unfill_f64_w4
#define SSUF f64_small
#define SWAVE
SMOOTH_WIDE_BEGIN
#include "orca_smooth_impl.h"
SMOOTH_WIDE_END
#undef SWAVE
#undef SM_DIAGS
#undef LW
#undef SFILL
#undef SUNFILL
#undef SSUF
#undef EXPF
#undef LOG1PF
#undef OUT_EXP
#undef REAL
#undef UINT
#undef EXP_MASK

/* lane counts, so that the caller can size the choice and checkpoint buffers */
int orca_lanes(int dtype_bits, int smooth, int small) {
  if (dtype_bits == 64) return small ? 4 : (smooth ? SW64 : W64);
  return small ? 8 : (smooth ? SW32 : W32);
}

/* ---------------------------------------------------------------------------------------
 * DTW rewards, one problem per iteration (the baselines' dtw_rewards, same float ops).
 *
 * D[i+1][j+1] = C[i][j] + min(min(D[i][j], D[i][j+1]), D[i+1][j]) with D[0][0] = 0 and the
 * rest of row and column 0 infinite; the path is backtracked from (m-1, n-1) choosing the
 * first minimum of (diagonal, up, left), and along row 0 left, along column 0 up (as the
 * reference: the infinite border alone would not keep a path of +inf costs, whose ties go
 * to the diagonal, inside the grid); r_t = -(sum of C on the path in row t) / (number of
 * path cells in row t); rows t >= m get 0. Only the valid m x n cells are read. A problem
 * with a NaN or -inf among them gets NaN at its valid steps (and is not backtracked); a
 * +inf cost is an infinitely bad match: the path avoids it where it can.
 * --------------------------------------------------------------------------------------- */
#define DEFINE_DTW(NAME, REAL)                                                              \
  typedef struct {                                                                            \
    const REAL *cost;                                                                         \
    const int64_t *nlen, *tlen;                                                               \
    REAL *out;                                                                                \
    int64_t T, N, begin, end;                                                                 \
    int bad;                                                                                  \
    int64_t *next; /* shared: the next problem (up to end) */                                 \
  } NAME##_job;                                                                               \
                                                                                              \
  static void *NAME##_worker(void *arg) {                                                     \
    NAME##_job *job = (NAME##_job *)arg;                                                      \
    const int64_t T = job->T, N = job->N, W = N + 1;                                          \
    REAL *D = (REAL *)malloc(sizeof(REAL) * (T + 1) * W);                                     \
    REAL *sum = (REAL *)malloc(sizeof(REAL) * T);                                             \
    REAL *cnt = (REAL *)malloc(sizeof(REAL) * T);                                             \
    if (!D || !sum || !cnt) { free(D); free(sum); free(cnt); job->bad = 2; return NULL; }     \
    for (int64_t p; (p = take_next(job->next)) < job->end;) {                                 \
      const REAL *C = job->cost + p * T * N;                                                  \
      const int64_t m = job->tlen ? job->tlen[p] : T, n = job->nlen ? job->nlen[p] : N;       \
      for (int64_t j = 0; j < W; ++j) D[j] = INFINITY;                                        \
      D[0] = 0;                                                                               \
      /* A NaN or -inf cost makes its cell NaN or -inf, and the min with the cell to the */   \
      /* left (its second operand) carries that to the row's last cell: one test a row. */   \
      int poison = 0;                                                                         \
      for (int64_t i = 0; i < m && !poison; ++i) {                                            \
        REAL *prev = D + i * W, *cur = D + (i + 1) * W;                                       \
        const REAL *c = C + i * N;                                                            \
        cur[0] = INFINITY;                                                                    \
        for (int64_t j = 0; j < n; ++j) {                                                     \
          REAL best = prev[j] < prev[j + 1] ? prev[j] : prev[j + 1];                          \
          best = best < cur[j] ? best : cur[j];                                               \
          cur[j + 1] = c[j] + best;                                                           \
        }                                                                                     \
        poison = !(cur[n] > -INFINITY);                                                       \
      }                                                                                       \
      REAL *o = job->out + p * T;                                                             \
      if (poison) {                                                                           \
        for (int64_t t = 0; t < T; ++t) o[t] = t < m ? (REAL)NAN : (REAL)0;                   \
        continue;                                                                             \
      }                                                                                       \
      for (int64_t t = 0; t < T; ++t) { sum[t] = 0; cnt[t] = 0; }                             \
      int64_t i = m - 1, j = n - 1;                                                           \
      for (;;) {                                                                              \
        sum[i] += C[i * N + j];                                                               \
        cnt[i] += 1;                                                                          \
        if (i == 0 && j == 0) break;                                                          \
        if (i == 0) { --j; continue; }                                                        \
        if (j == 0) { --i; continue; }                                                        \
        const REAL dg = D[i * W + j], up = D[i * W + j + 1], lf = D[(i + 1) * W + j];        \
        if (dg <= up && dg <= lf) { --i; --j; }                                               \
        else if (up <= lf) { --i; }                                                           \
        else { --j; }                                                                         \
      }                                                                                       \
      for (int64_t t = 0; t < T; ++t) o[t] = t < m ? -sum[t] / cnt[t] : (REAL)0;              \
    }                                                                                         \
    free(D); free(sum); free(cnt);                                                            \
    return NULL;                                                                              \
  }                                                                                           \
                                                                                              \
  int NAME(const REAL *cost, int64_t M, int64_t T, int64_t N, const int64_t *nlen,            \
           const int64_t *tlen, REAL *out, int n_threads) {                                   \
    if (!sizes_ok(M, T, N) || !lengths_ok(nlen, M, N) || !lengths_ok(tlen, M, T))             \
      return ORCA_BADARG;                                                                     \
    if (M == 0) return ORCA_OK;                                                               \
    if (n_threads < 1) n_threads = 1;                                                         \
    if (n_threads > M) n_threads = (int)(M > 0 ? M : 1);                                      \
    if (n_threads > MAX_THREADS) n_threads = MAX_THREADS;                                     \
    NAME##_job jobs[MAX_THREADS];                                                             \
    int64_t next = 0;                                                                         \
    for (int k = 0; k < n_threads; ++k)                                                       \
      jobs[k] = (NAME##_job){cost, nlen, tlen, out, T, N, 0, M, 0, &next};                    \
    run_threads(NAME##_worker, jobs, sizeof jobs[0], n_threads);                              \
    int bad = 0;                                                                              \
    for (int k = 0; k < n_threads; ++k)                                                       \
      if (jobs[k].bad > bad) bad = jobs[k].bad;                                               \
    return bad;                                                                               \
  }

DEFINE_DTW(dtw_rewards_f32, float)
DEFINE_DTW(dtw_rewards_f64, double)
