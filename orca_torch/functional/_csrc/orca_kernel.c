/*
 * ORCA log rewards on the CPU, exact, batched over independent problems.
 *
 * For one problem with log probabilities p[t][j] = -cost[t][j] / tau the accumulated log
 * coverage is L[t][j] = max(L[t-1][j], L[t][j-1] + p[t][j]) (L[t][-1] + p[t][0] read as
 * p[t][0], L[-1][.] = -inf) for j <= n-2, and the log reward is L[t][n-2] + p[t][n-1]
 * (p[t][0] when n = 1).
 *
 * The recursion is serial along j within a row, so one problem alone is latency bound.
 * W problems run in lockstep instead: each learner row of the W problems is transposed into
 * a (N, W) tile, and the j loop updates W lanes at once, which the compiler vectorises. The
 * work is split over blocks of W problems between threads.
 *
 * Only adds and maxes are used, in the input precision, as in the reference recursion.
 * The kernel reports (return value 1) a NaN or inf among the valid cost entries; an overflow
 * of -cost / tau shows as a -inf reward, which the caller checks.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>


/* Runs fn on jobs[0..n) (each job_size bytes): job 0 on the calling thread, the others on
 * threads of their own (or here, should a thread fail to start). */
typedef void *(*worker_fn)(void *);
#define MAX_THREADS 64
static void run_threads(worker_fn fn, void *jobs, size_t job_size, int n) {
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

/* Tile filling: tile[j * W + w] = base[off[w] + j] for j < nmax, i.e. row t of W problems
 * transposed. This is the kernel's main memory work; with AVX it is done in 8x8 blocks by
 * register shuffles instead of one scalar store per element. */
#define W32 32
#define W64 16

static void fill_f64(const double *base, const int64_t *off, int64_t nmax, double *tile) {
  for (int w = 0; w < W64; ++w) {
    const double *row = base + off[w];
    for (int64_t j = 0; j < nmax; ++j) tile[j * W64 + w] = row[j];
  }
}

#if defined(__AVX__)
#include <immintrin.h>
static void fill_f32(const float *base, const int64_t *off, int64_t nmax, float *tile) {
  const int64_t n8 = nmax & ~(int64_t)7;
  for (int g = 0; g < W32; g += 8) {
    const float *r[8];
    for (int k = 0; k < 8; ++k) r[k] = base + off[g + k];
    for (int64_t j = 0; j < n8; j += 8) {
      __m256 a0 = _mm256_loadu_ps(r[0] + j), a1 = _mm256_loadu_ps(r[1] + j);
      __m256 a2 = _mm256_loadu_ps(r[2] + j), a3 = _mm256_loadu_ps(r[3] + j);
      __m256 a4 = _mm256_loadu_ps(r[4] + j), a5 = _mm256_loadu_ps(r[5] + j);
      __m256 a6 = _mm256_loadu_ps(r[6] + j), a7 = _mm256_loadu_ps(r[7] + j);
      __m256 t0 = _mm256_unpacklo_ps(a0, a1), t1 = _mm256_unpackhi_ps(a0, a1);
      __m256 t2 = _mm256_unpacklo_ps(a2, a3), t3 = _mm256_unpackhi_ps(a2, a3);
      __m256 t4 = _mm256_unpacklo_ps(a4, a5), t5 = _mm256_unpackhi_ps(a4, a5);
      __m256 t6 = _mm256_unpacklo_ps(a6, a7), t7 = _mm256_unpackhi_ps(a6, a7);
      __m256 s0 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(1, 0, 1, 0));
      __m256 s1 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(3, 2, 3, 2));
      __m256 s2 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(1, 0, 1, 0));
      __m256 s3 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(3, 2, 3, 2));
      __m256 s4 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(1, 0, 1, 0));
      __m256 s5 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(3, 2, 3, 2));
      __m256 s6 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(1, 0, 1, 0));
      __m256 s7 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(3, 2, 3, 2));
      float *d = tile + j * W32 + g;
      _mm256_storeu_ps(d + 0 * W32, _mm256_permute2f128_ps(s0, s4, 0x20));
      _mm256_storeu_ps(d + 1 * W32, _mm256_permute2f128_ps(s1, s5, 0x20));
      _mm256_storeu_ps(d + 2 * W32, _mm256_permute2f128_ps(s2, s6, 0x20));
      _mm256_storeu_ps(d + 3 * W32, _mm256_permute2f128_ps(s3, s7, 0x20));
      _mm256_storeu_ps(d + 4 * W32, _mm256_permute2f128_ps(s0, s4, 0x31));
      _mm256_storeu_ps(d + 5 * W32, _mm256_permute2f128_ps(s1, s5, 0x31));
      _mm256_storeu_ps(d + 6 * W32, _mm256_permute2f128_ps(s2, s6, 0x31));
      _mm256_storeu_ps(d + 7 * W32, _mm256_permute2f128_ps(s3, s7, 0x31));
    }
    for (int k = 0; k < 8; ++k)
      for (int64_t j = n8; j < nmax; ++j) tile[j * W32 + g + k] = r[k][j];
  }
}
#else
static void fill_f32(const float *base, const int64_t *off, int64_t nmax, float *tile) {
  for (int w = 0; w < W32; ++w) {
    const float *row = base + off[w];
    for (int64_t j = 0; j < nmax; ++j) tile[j * W32 + w] = row[j];
  }
}
#endif

#define DEFINE_KERNEL(NAME, REAL, UINT, EXP_MASK, W, FILL)                                                          \
  typedef struct {                                                                            \
    const REAL *cost;                                                                         \
    const int64_t *nlen;                                                                      \
    const int64_t *tlen;                                                                      \
    REAL *out;                                                                                \
    int64_t M, T, N, block_begin, block_end;                                                  \
    REAL scale;                                                                               \
    int bad;                                                                                  \
  } NAME##_job;                                                                               \
                                                                                              \
  static void NAME##_block(NAME##_job *job, int64_t m0, REAL *prev, REAL *tile) {             \
    const int64_t T = job->T, N = job->N;                                                     \
    int64_t nl[W], tl[W];                                                                     \
    int lanes = (int)((job->M - m0) < W ? (job->M - m0) : W);                                 \
    int64_t nmax = 1, tmax = 0, nmin = N, tmin = T;                                           \
    /* unused lanes (past the last problem) replay the last problem: no masking needed */   \
    for (int w = 0; w < W; ++w) {                                                             \
      const int64_t m = m0 + (w < lanes ? w : lanes - 1);                                     \
      nl[w] = job->nlen ? job->nlen[m] : N;                                                   \
      tl[w] = job->tlen ? job->tlen[m] : T;                                                   \
      if (nl[w] > nmax) nmax = nl[w];                                                         \
      if (nl[w] < nmin) nmin = nl[w];                                                         \
      if (tl[w] > tmax) tmax = tl[w];                                                         \
      if (tl[w] < tmin) tmin = tl[w];                                                         \
    }                                                                                         \
    const int uniform = (nmin == nmax);                                                       \
    int32_t nm2[W]; /* 32-bit so that the per-lane select vectorises with float lanes */     \
    int64_t off[W];                                                                           \
    for (int w = 0; w < W; ++w) {                                                             \
      nm2[w] = (int32_t)(nl[w] - 2);                                                          \
      off[w] = (int64_t)(w < lanes ? w : lanes - 1) * T * N;                                  \
    }                                                                                         \
    for (int64_t k = 0; k < N * W; ++k) { prev[k] = -INFINITY; tile[k] = 0; }                 \
    int bad_lane = 0;                                                                         \
    for (int64_t t = 0; t < tmax; ++t) {                                                      \
      FILL(job->cost + (m0 * T + t) * N, off, nmax, tile);                                    \
      if (!(uniform && t < tmin)) { /* zero the padding and the rows past a lane's end */    \
        for (int w = 0; w < W; ++w) {                                                         \
          const int64_t n = t < tl[w] ? nl[w] : 0;                                            \
          for (int64_t j = n; j < nmax; ++j) tile[j * W + w] = 0;                             \
        }                                                                                     \
      }                                                                                       \
      /* scale, and test for NaN/inf on the bit patterns (an OR reduction: it vectorises) */ \
      UINT nonfinite = 0;                                                                     \
      for (int64_t k = 0; k < nmax * W; ++k) {                                                \
        REAL v = tile[k] * job->scale;                                                        \
        UINT u;                                                                               \
        memcpy(&u, &v, sizeof u);                                                             \
        nonfinite |= (UINT)((u & EXP_MASK) == EXP_MASK);                                      \
        tile[k] = v;                                                                          \
      }                                                                                       \
      bad_lane |= nonfinite != 0;                                                             \
      REAL x[W], rec[W];                                                                      \
      for (int w = 0; w < W; ++w) {                                                           \
        REAL p = tile[w], q = prev[w];                                                        \
        x[w] = q > p ? q : p;                                                                 \
        prev[w] = x[w];                                                                       \
        rec[w] = x[w];                                                                        \
      }                                                                                       \
      if (uniform) {                                                                          \
        for (int64_t j = 1; j < nmax - 1; ++j) {                                              \
          REAL *pj = prev + j * W;                                                            \
          const REAL *tj = tile + j * W;                                                      \
          for (int w = 0; w < W; ++w) {                                                       \
            REAL v = x[w] + tj[w];                                                            \
            x[w] = pj[w] > v ? pj[w] : v;                                                     \
            pj[w] = x[w];                                                                     \
          }                                                                                   \
        }                                                                                     \
        for (int w = 0; w < W; ++w) rec[w] = x[w];                                            \
      } else {                                                                                \
        for (int64_t j = 1; j < nmax - 1; ++j) {                                              \
          REAL *pj = prev + j * W;                                                            \
          const REAL *tj = tile + j * W;                                                      \
          for (int w = 0; w < W; ++w) {                                                       \
            REAL v = x[w] + tj[w];                                                            \
            x[w] = pj[w] > v ? pj[w] : v;                                                     \
            pj[w] = x[w];                                                                     \
            rec[w] = (nm2[w] == (int32_t)j) ? x[w] : rec[w];                                  \
          }                                                                                   \
        }                                                                                     \
      }                                                                                       \
      for (int w = 0; w < lanes; ++w) {                                                       \
        REAL *o = job->out + (m0 + w) * T + t;                                                \
        if (t >= tl[w]) { *o = 0; continue; }                                                 \
        REAL last = tile[(nl[w] - 1) * W + w];                                                \
        *o = nl[w] == 1 ? last : rec[w] + last;                                               \
      }                                                                                       \
    }                                                                                         \
    for (int w = 0; w < lanes; ++w)                                                           \
      for (int64_t t = tmax; t < T; ++t) job->out[(m0 + w) * T + t] = 0;                      \
    if (bad_lane) job->bad = 1;                                                               \
  }                                                                                           \
                                                                                              \
  static void *NAME##_worker(void *arg) {                                                     \
    NAME##_job *job = (NAME##_job *)arg;                                                      \
    REAL *buf = (REAL *)malloc(sizeof(REAL) * 2 * job->N * W);                                \
    if (!buf) { job->bad = 2; return NULL; }                                                  \
    for (int64_t b = job->block_begin; b < job->block_end; ++b)                               \
      NAME##_block(job, b * W, buf, buf + job->N * W);                                        \
    free(buf);                                                                                \
    return NULL;                                                                              \
  }                                                                                           \
                                                                                              \
  int NAME(const REAL *cost, int64_t M, int64_t T, int64_t N, const int64_t *nlen,            \
           const int64_t *tlen, REAL scale, REAL *out, int n_threads) {                       \
    int64_t blocks = (M + W - 1) / W;                                                         \
    if (n_threads < 1) n_threads = 1;                                                         \
    if (n_threads > blocks) n_threads = (int)(blocks > 0 ? blocks : 1);                       \
    if (n_threads > MAX_THREADS) n_threads = MAX_THREADS;                                     \
    NAME##_job jobs[MAX_THREADS];                                                             \
    for (int i = 0; i < n_threads; ++i)                                                       \
      jobs[i] = (NAME##_job){cost, nlen, tlen, out, M, T, N,                                  \
                             blocks * i / n_threads, blocks * (i + 1) / n_threads, scale, 0}; \
    run_threads(NAME##_worker, jobs, sizeof jobs[0], n_threads);                              \
    int bad = 0;                                                                              \
    for (int i = 0; i < n_threads; ++i)                                                       \
      if (jobs[i].bad > bad) bad = jobs[i].bad;                                               \
    return bad;                                                                               \
  }

DEFINE_KERNEL(orca_log_rewards_f32, float, uint32_t, 0x7f800000u, W32, fill_f32)
DEFINE_KERNEL(orca_log_rewards_f64, double, uint64_t, 0x7ff0000000000000ull, W64, fill_f64)

/* ---------------------------------------------------------------------------------------
 * DTW rewards, one problem per iteration (the baselines' dtw_rewards, same float ops).
 *
 * D[i+1][j+1] = C[i][j] + min(min(D[i][j], D[i][j+1]), D[i+1][j]) with D[0][0] = 0 and the
 * rest of row and column 0 infinite; the path is backtracked from (m-1, n-1) choosing the
 * first minimum of (diagonal, up, left); r_t = -(sum of C on the path in row t) / (number
 * of path cells in row t); rows t >= m get 0. The cost's padding must be finite (it is
 * never read for the valid problem but the accumulation runs over the full T x N).
 * --------------------------------------------------------------------------------------- */
#define DEFINE_DTW(NAME, REAL)                                                                \
  typedef struct {                                                                            \
    const REAL *cost;                                                                         \
    const int64_t *nlen, *tlen;                                                               \
    REAL *out;                                                                                \
    int64_t T, N, begin, end;                                                                 \
    int bad;                                                                                  \
  } NAME##_job;                                                                               \
                                                                                              \
  static void *NAME##_worker(void *arg) {                                                     \
    NAME##_job *job = (NAME##_job *)arg;                                                      \
    const int64_t T = job->T, N = job->N, W = N + 1;                                          \
    REAL *D = (REAL *)malloc(sizeof(REAL) * (T + 1) * W);                                     \
    REAL *sum = (REAL *)malloc(sizeof(REAL) * T);                                             \
    REAL *cnt = (REAL *)malloc(sizeof(REAL) * T);                                             \
    if (!D || !sum || !cnt) { free(D); free(sum); free(cnt); job->bad = 2; return NULL; }     \
    for (int64_t p = job->begin; p < job->end; ++p) {                                         \
      const REAL *C = job->cost + p * T * N;                                                  \
      const int64_t m = job->tlen ? job->tlen[p] : T, n = job->nlen ? job->nlen[p] : N;       \
      for (int64_t j = 0; j < W; ++j) D[j] = INFINITY;                                        \
      D[0] = 0;                                                                               \
      for (int64_t i = 0; i < m; ++i) {                                                       \
        REAL *prev = D + i * W, *cur = D + (i + 1) * W;                                       \
        const REAL *c = C + i * N;                                                            \
        cur[0] = INFINITY;                                                                    \
        for (int64_t j = 0; j < n; ++j) {                                                     \
          REAL best = prev[j] < prev[j + 1] ? prev[j] : prev[j + 1];                          \
          best = best < cur[j] ? best : cur[j];                                               \
          cur[j + 1] = c[j] + best;                                                           \
        }                                                                                     \
      }                                                                                       \
      for (int64_t t = 0; t < T; ++t) { sum[t] = 0; cnt[t] = 0; }                             \
      int64_t i = m - 1, j = n - 1;                                                           \
      for (;;) {                                                                              \
        sum[i] += C[i * N + j];                                                               \
        cnt[i] += 1;                                                                          \
        if (i == 0 && j == 0) break;                                                          \
        const REAL dg = D[i * W + j], up = D[i * W + j + 1], lf = D[(i + 1) * W + j];        \
        if (dg <= up && dg <= lf) { --i; --j; }                                               \
        else if (up <= lf) { --i; }                                                           \
        else { --j; }                                                                         \
      }                                                                                       \
      REAL *o = job->out + p * T;                                                             \
      for (int64_t t = 0; t < T; ++t) o[t] = t < m ? -sum[t] / cnt[t] : (REAL)0;              \
    }                                                                                         \
    free(D); free(sum); free(cnt);                                                            \
    return NULL;                                                                              \
  }                                                                                           \
                                                                                              \
  int NAME(const REAL *cost, int64_t M, int64_t T, int64_t N, const int64_t *nlen,            \
           const int64_t *tlen, REAL *out, int n_threads) {                                   \
    if (n_threads < 1) n_threads = 1;                                                         \
    if (n_threads > M) n_threads = (int)(M > 0 ? M : 1);                                      \
    if (n_threads > MAX_THREADS) n_threads = MAX_THREADS;                                     \
    NAME##_job jobs[MAX_THREADS];                                                             \
    for (int k = 0; k < n_threads; ++k)                                                       \
      jobs[k] = (NAME##_job){cost, nlen, tlen, out, T, N, M * k / n_threads,                  \
                             M * (k + 1) / n_threads, 0};                                     \
    run_threads(NAME##_worker, jobs, sizeof jobs[0], n_threads);                              \
    int bad = 0;                                                                              \
    for (int k = 0; k < n_threads; ++k)                                                       \
      if (jobs[k].bad > bad) bad = jobs[k].bad;                                               \
    return bad;                                                                               \
  }

DEFINE_DTW(dtw_rewards_f32, float)
DEFINE_DTW(dtw_rewards_f64, double)
