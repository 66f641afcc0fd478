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

#define DEFINE_KERNEL(NAME, REAL, UINT, EXP_MASK, W)                                                          \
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
    int64_t nmax = 1, tmax = 0, nmin = N;                                                     \
    for (int w = 0; w < W; ++w) {                                                             \
      nl[w] = w < lanes ? (job->nlen ? job->nlen[m0 + w] : N) : 1;                            \
      tl[w] = w < lanes ? (job->tlen ? job->tlen[m0 + w] : T) : 0;                            \
      if (nl[w] > nmax) nmax = nl[w];                                                         \
      if (w < lanes && nl[w] < nmin) nmin = nl[w];                                            \
      if (tl[w] > tmax) tmax = tl[w];                                                         \
    }                                                                                         \
    const int uniform = (nmin == nmax);                                                       \
    int64_t nm2[W], off[W];                                                                   \
    for (int w = 0; w < W; ++w) {                                                             \
      nm2[w] = nl[w] - 2;                                                                     \
      off[w] = (int64_t)(w < lanes ? w : lanes - 1) * T * N; /* unused lanes re-read one */   \
    }                                                                                         \
    for (int64_t k = 0; k < N * W; ++k) { prev[k] = -INFINITY; tile[k] = 0; }                 \
    int bad_lane = 0;                                                                         \
    for (int64_t t = 0; t < tmax; ++t) {                                                      \
      /* gather row t of the W problems into the (N, W) tile: strided loads, contiguous   \
         stores, which the compiler turns into vector gathers */                          \
      const REAL *base = job->cost + (m0 * T + t) * N;                                        \
      for (int64_t j = 0; j < nmax; ++j) {                                                    \
        REAL *tj = tile + j * W;                                                              \
        for (int w = 0; w < W; ++w) {                                                         \
          REAL v = base[off[w] + j];                                                          \
          tj[w] = (j < nl[w] && t < tl[w]) ? v : (REAL)0;                                     \
        }                                                                                     \
      }                                                                                       \
      /* NaN/inf test on the bit patterns: an OR reduction, which vectorises */               \
      UINT nonfinite = 0;                                                                     \
      for (int64_t k = 0; k < nmax * W; ++k) {                                                \
        UINT u;                                                                               \
        memcpy(&u, tile + k, sizeof u);                                                       \
        nonfinite |= (UINT)((u & EXP_MASK) == EXP_MASK);                                      \
      }                                                                                       \
      bad_lane |= nonfinite != 0;                                                             \
      for (int64_t k = 0; k < nmax * W; ++k) tile[k] *= job->scale;                           \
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
            rec[w] = (nm2[w] == j) ? x[w] : rec[w];                                           \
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
    if (n_threads > 64) n_threads = 64;                                                       \
    NAME##_job jobs[64];                                                                      \
    pthread_t threads[64];                                                                    \
    int started[64];                                                                          \
    for (int i = 0; i < n_threads; ++i) {                                                     \
      jobs[i] = (NAME##_job){cost, nlen, tlen, out, M, T, N,                                  \
                             blocks * i / n_threads, blocks * (i + 1) / n_threads, scale, 0}; \
      started[i] = 0;                                                                         \
    }                                                                                         \
    for (int i = 1; i < n_threads; ++i)                                                       \
      started[i] = pthread_create(&threads[i], NULL, NAME##_worker, &jobs[i]) == 0;           \
    NAME##_worker(&jobs[0]);                                                                  \
    int bad = jobs[0].bad;                                                                    \
    for (int i = 1; i < n_threads; ++i) {                                                     \
      if (started[i]) pthread_join(threads[i], NULL);                                         \
      else NAME##_worker(&jobs[i]);                                                           \
      if (jobs[i].bad > bad) bad = jobs[i].bad;                                               \
    }                                                                                         \
    return bad;                                                                               \
  }

DEFINE_KERNEL(orca_log_rewards_f32, float, uint32_t, 0x7f800000u, 32)
DEFINE_KERNEL(orca_log_rewards_f64, double, uint64_t, 0x7ff0000000000000ull, 16)
