/*
 * Hard ORCA's forward of one float32 problem on AVX2 (included by orca_kernel.c where
 * __AVX2__ is defined; it uses tr8_ps). hw_fwd_one_f32 calls it first.
 */

/* One problem's hard forward (float32, AVX2) by skewed strips of 32 rows: row t0 + r of a
 * strip works on column s - r at step s, its 32 rows being the lanes of 4 ymm registers, so
 * that one step updates 32 cells whose inputs are all from the step before. A row's "up" is
 * the row above's value of the step before: the lanes shifted by one (lane 0 of the strip
 * takes the previous strip's last row, kept in prev[]). The costs of 8 steps come from 32
 * unaligned row loads, each row offset by its lane, and four 8x8 transposes, out of a
 * zero-padded staging copy of the strip (scaled, and checked for NaN/inf as it is copied).
 * The same float operations per cell as the row and diagonal layouts, so the same values:
 * column 0 adds p to -0.0 (the exact additive identity), ties keep the new value
 * (max(up, v) is up > v ? up : v). Returns -1 (the caller's other layouts do it) for a
 * non-finite p or no memory, else 0 with out[0, m) holding the log rewards. */
#define HS_H 32
#define HS_LP 32 /* left padding of a staging row: >= HS_H - 1, a multiple of 8 */
static int hs_fwd_f32(const float *C, int64_t N, int64_t n, int64_t m, float scale, float *out) {
  const int64_t na = n - 1;
  const int64_t nblk = (na + HS_H - 1 + 7) / 8, steps = nblk * 8;
  const int64_t RW = HS_LP + steps; /* staging row: columns [-HS_LP, steps) */
  /* (every vector access is unaligned: plain malloc) */
  float *buf = (float *)malloc(sizeof(float) * (size_t)(HS_H * RW + steps + 2 * HS_H + 8));
  if (!buf) return -1;
  float *stage = buf, *prev = buf + HS_H * RW, *fin = prev + steps, *tmp = fin + HS_H;
  memset(stage, 0, sizeof(float) * (size_t)(HS_H * RW));
  for (int64_t s = 0; s < steps; ++s) prev[s] = -INFINITY;
  const __m256i rot = _mm256_setr_epi32(7, 0, 1, 2, 3, 4, 5, 6);
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  uint32_t nonfinite = 0;
  for (int64_t t0 = 0; t0 < m; t0 += HS_H) {
    const int rows = (int)(m - t0 < HS_H ? m - t0 : HS_H);
    for (int r = 0; r < HS_H; ++r) {
      float *d = stage + r * RW + HS_LP;
      if (r < rows) {
        const float *c = C + (t0 + r) * N;
        for (int64_t j = 0; j < n; ++j) {
          const float v = c[j] * scale;
          uint32_t u;
          memcpy(&u, &v, sizeof u);
          nonfinite |= (uint32_t)((u & 0x7f800000u) == 0x7f800000u);
          d[j] = v;
        }
      } else {
        for (int64_t j = 0; j < n; ++j) d[j] = 0;
      }
    }
    if (nonfinite) break;
    __m256 X0 = _mm256_set1_ps(-0.0f), X1 = X0, X2 = X0, X3 = X0;
    for (int64_t s0 = 0; s0 < steps; s0 += 8) {
      __m256 P[4][8];
      for (int g = 0; g < 4; ++g) {
        for (int i = 0; i < 8; ++i) {
          const int r = 8 * g + i;
          P[g][i] = _mm256_loadu_ps(stage + r * RW + HS_LP + s0 - r);
        }
        tr8_ps(P[g]);
      }
      for (int k = 0; k < 8; ++k) {
        const int64_t s = s0 + k;
        const __m256 r0 = _mm256_permutevar8x32_ps(X0, rot), r1 = _mm256_permutevar8x32_ps(X1, rot);
        const __m256 r2 = _mm256_permutevar8x32_ps(X2, rot), r3 = _mm256_permutevar8x32_ps(X3, rot);
        const __m256 u0 = _mm256_blend_ps(r0, _mm256_broadcast_ss(prev + s), 1);
        const __m256 u1 = _mm256_blend_ps(r1, r0, 1), u2 = _mm256_blend_ps(r2, r1, 1);
        const __m256 u3 = _mm256_blend_ps(r3, r2, 1);
        __m256 n0 = _mm256_max_ps(u0, _mm256_add_ps(X0, P[0][k]));
        __m256 n1 = _mm256_max_ps(u1, _mm256_add_ps(X1, P[1][k]));
        __m256 n2 = _mm256_max_ps(u2, _mm256_add_ps(X2, P[2][k]));
        __m256 n3 = _mm256_max_ps(u3, _mm256_add_ps(X3, P[3][k]));
        if (s < HS_H - 1) { /* rows below row s have not started: they keep -0.0 */
          const __m256i sv = _mm256_set1_epi32((int)s);
          n0 = _mm256_blendv_ps(n0, X0, _mm256_castsi256_ps(_mm256_cmpgt_epi32(lane, sv)));
          n1 = _mm256_blendv_ps(n1, X1, _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_add_epi32(lane, _mm256_set1_epi32(8)), sv)));
          n2 = _mm256_blendv_ps(n2, X2, _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_add_epi32(lane, _mm256_set1_epi32(16)), sv)));
          n3 = _mm256_blendv_ps(n3, X3, _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_add_epi32(lane, _mm256_set1_epi32(24)), sv)));
        }
        X0 = n0; X1 = n1; X2 = n2; X3 = n3;
        const int64_t jl = s - (HS_H - 1); /* the strip's last row: its column at this step */
        if (jl >= 0) _mm_store_ss(prev + jl, _mm_permute_ps(_mm256_extractf128_ps(X3, 1), 3));
        const int64_t rf = s - (na - 1); /* the row that finished its last column */
        if (rf >= 0 && rf < HS_H) {
          const __m256 Xg = rf < 8 ? X0 : rf < 16 ? X1 : rf < 24 ? X2 : X3;
          _mm256_storeu_ps(tmp, Xg);
          fin[rf] = tmp[rf & 7];
        }
      }
    }
    for (int r = 0; r < rows; ++r) out[t0 + r] = fin[r] + C[(t0 + r) * N + n - 1] * scale;
  }
  free(buf);
  return nonfinite ? -1 : 0;
}
