"""Where one rollout's smooth ORCA forward spends its time: the anti-diagonal kernel's parts.

Compiles a small C harness that includes the library's own kernel source
(``_native._CSRC/orca_kernel.c``) with the library's flags (``_native._flag_sets()``, the
tuned build, or ``$ORCA_TORCH_MARCH``) and times, in one process, interleaved by round:

* ``whole``: ``orca_smooth_fwd_one_f32_small`` (what ``orca_rewards(cost, smooth=g)`` runs
  for one rollout), checks and allocation included;
* ``skew``: the skewed copy of the scaled costs (``sm_skew_``);
* ``diagonals``: the recursion along the anti-diagonals as the compiler vectorises it
  (``sm_diags_``, the kernel's loop before ``sm_diags_v_``; what a build without AVX2 runs);
* ``diagonals, vectors``: the same recursion in explicit vectors (``sm_diags_v_``, what
  ``whole`` runs with AVX2 and FMA; null without);
* ``diagonals, shift 1`` and ``shift 0``: a copy of that loop reading ``prev[j - 1]`` (as
  the kernel does) or ``prev[j]`` (the same operations, every load aligned with the
  previous diagonal's stores; wrong values): how much the one-column shift costs through
  store-to-load forwarding.

    python -m benchmarks.smooth_wave_parts [--T 125 --N 50] [--rounds 7] \
        [--out benchmarks/results/smooth_wave_parts.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HARNESS = r"""
#include "KERNEL"
#include <stdio.h>
#include <time.h>
static double now(void) {
  struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + t.tv_nsec * 1e-9;
}
static void diags_shift(int64_t tl, int64_t W, int64_t D, float *pa, float *pb,
                        const float *qd, int64_t sh) {
  for (int64_t d = 0; d < D; ++d) {
    const int64_t jlo = d - tl + 1 > 0 ? d - tl + 1 : 0, jhi = d < W - 1 ? d : W - 1;
    const float *prev = (d & 1) ? pa : pb;
    float *cur = (d & 1) ? pb : pa;
    const float *q = qd + d * W;
    for (int64_t j = jlo; j <= jhi; ++j) cur[j] = lae_f32_small(prev[j], prev[j - sh] + q[j]);
  }
}
static void reset(float *pa, float *pb, int64_t W) {
  pa[-1] = pb[-1] = 0;
  for (int64_t j = 0; j < W; ++j) pa[j] = pb[j] = -INFINITY;
}
int main(int argc, char **argv) {
  const int64_t T = atoll(argv[1]), N = atoll(argv[2]), rounds = atoll(argv[3]);
  /* about 2e7 cells a part a round */
  const int64_t W = N - 1, D = T + W - 1, n = 20000000 / (T * N) + 1;
  float *c = malloc(sizeof(float) * T * N), *out = malloc(sizeof(float) * T);
  float *qd = malloc(sizeof(float) * D * W), *buf = malloc(sizeof(float) * 2 * (W + 1));
  float *pa = buf + 1, *pb = buf + W + 2;
  srand(0);
  for (int64_t i = 0; i < T * N; ++i) c[i] = (float)(rand() % 2000) / 1000.0f;
  const float sq = -10.0f; /* tau 1, gamma 0.1 */
  sm_skew_f32_small(c, N, T, W, sq, 0, D, qd);
  for (int64_t r = 0; r < rounds; ++r) {
    double t0 = now();
    for (int64_t i = 0; i < n; ++i) orca_smooth_fwd_one_f32_small(c, T, N, 1.0f, 0.1f, out, 0);
    double t1 = now();
    for (int64_t i = 0; i < n; ++i) sm_skew_f32_small(c, N, T, W, sq, 0, D, qd);
    double t2 = now();
    for (int64_t i = 0; i < n; ++i) {
      reset(pa, pb, W);
      sm_diags_f32_small(T, W, 0, D, pa, pb, qd, NULL, out);
    }
    double t3 = now();
    for (int64_t i = 0; i < n; ++i) { reset(pa, pb, W); diags_shift(T, W, D, pa, pb, qd, 1); }
    double t4 = now();
    for (int64_t i = 0; i < n; ++i) { reset(pa, pb, W); diags_shift(T, W, D, pa, pb, qd, 0); }
    double t5 = now(), t6 = t5;
#ifdef ORCA_SWAVE_VEC_F32
    {
      float *va, *vb, *rest, *blk = sm_cols_f32_small(W, 0, 0, &va, &vb, &rest);
      t5 = now();
      for (int64_t i = 0; i < n; ++i) {
        for (int64_t j = 0; j < W; ++j) va[j] = vb[j] = -INFINITY;
        sm_diags_v_f32_small(T, W, 0, D, va, vb, qd, NULL, out);
      }
      t6 = now();
      free(blk);
    }
#endif
    printf("%g %g %g %g %g %g\n", (t1 - t0) / n * 1e6, (t2 - t1) / n * 1e6, (t3 - t2) / n * 1e6,
           (t4 - t3) / n * 1e6, (t5 - t4) / n * 1e6, (t6 - t5) / n * 1e6);
  }
  return 0;
}
"""
PARTS = ["whole", "skew", "diagonals", "diagonals, shift 1", "diagonals, shift 0",
         "diagonals, vectors"]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--T", type=int, default=125)
    ap.add_argument("--N", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--out", default=None, help="write the result JSON here")
    args = ap.parse_args(argv)
    if args.T < 1 or args.N < 2 or args.rounds < 1:
        raise SystemExit(f"need --T >= 1, --N >= 2, --rounds >= 1; got {vars(args)}")
    from benchmarks.machine import machine
    from orca_torch.functional import _native

    flags = [f for f in _native._flag_sets()[0] if f not in ("-shared", "-fPIC")]
    cc = _native._compiler()
    if cc is None:
        raise SystemExit("no C compiler (cc, gcc or clang) found")
    with tempfile.TemporaryDirectory(prefix="smooth_wave_parts_") as tmp:
        src, exe = Path(tmp) / "h.c", Path(tmp) / "h"
        src.write_text(HARNESS.replace("KERNEL", str(_native._CSRC / "orca_kernel.c")))
        subprocess.run([cc, *flags, str(src), "-o", str(exe), "-lm"], check=True)
        proc = subprocess.run([str(exe), str(args.T), str(args.N), str(args.rounds)],
                              capture_output=True, text=True, check=True)
    rows = [list(map(float, line.split())) for line in proc.stdout.splitlines()]
    us = {p: statistics.median(r[k] for r in rows) for k, p in enumerate(PARTS)}
    if not us["diagonals, vectors"]:  # a build without AVX2 and FMA has no vector loop
        us["diagonals, vectors"] = None
        rows = [r[:-1] + [None] for r in rows]
    res = {"what": "us per call of the one-rollout smooth forward (float32) and its parts, "
                   "median over rounds", "size": f"1x{args.T}x{args.N}",
           "command": "python -m benchmarks.smooth_wave_parts " + " ".join(sys.argv[1:]),
           "flags": [cc, *flags], "machine": machine(), "us": us,
           "us_by_round": {p: [r[k] for r in rows] for k, p in enumerate(PARTS)}}
    for p in PARTS:
        print(f"{p:>20}: " + ("-" if us[p] is None else f"{us[p]:.2f} us"))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    return res


if __name__ == "__main__":
    main()
