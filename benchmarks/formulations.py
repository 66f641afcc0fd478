"""One-off study: pure-torch formulations of the hard ORCA recursion, timed side by side.

    python benchmarks/formulations.py

The library's torch path keeps the column scan (``torch.cummax`` along T, one call per demo
column) although it is not the fastest on this CPU (see the table below): it is exact (only
adds and maxes; ``row_scan`` loses ~eps * |cumsum| to its subtraction), it keeps one saved
tensor per column for autograd (doubling keeps log2(T)), its smooth variant is the same
code with ``logcumsumexp``, and it launches N kernels where doubling launches ~2 N log2(T),
which matters on CUDA, where the torch path is the one used. On CPU the native kernel
(``backend="native"``, 20-40x faster than any of these) is the default. Measured here
(2 threads, quiet machine, us per rollout)::

    | B x T x N    | column_scan | column_doubling | column_doubling_tb | row_scan | wavefront |
    | 1x100x100    |         857 |            6033 |               4904 |     1605 |      8179 |
    | 256x100x100  |         193 |             110 |                 81 |      121 |       497 |
    | 1024x100x100 |         149 |              91 |                 87 |       81 |         - |
    | 256x300x100  |         371 |             304 |                272 |      183 |         - |
    | 64x500x500   |        4931 |            2703 |               2491 |     1742 |         - |

The alternatives live only here, as the record of the choice:

* ``column_doubling``: the cummax along T replaced by log2(T) passes of ``torch.maximum``
  over shifted copies (Hillis-Steele), in preallocated buffers (no autograd);
* ``column_doubling_tb``: the same on a (N, T, B) layout, so shifts move whole rows;
* ``row_scan``: a Python loop over T; each row from the previous one by one cumsum and one
  cummax (``x_j - S_j = max(0, cummax(a - S))``), which loses precision to the subtraction;
* ``wavefront``: a loop over the T + N - 1 anti-diagonals.

Each is checked against the library before timing. Times are per rollout, median of 5.
"""

from __future__ import annotations

import math
import time

import torch

from orca_torch.functional import orca_rewards


def column_scan(cost):
    return orca_rewards(cost, log=True, backend="torch")


def _doubling(v, buf):
    T = v.shape[-1]
    s, a, b = 1, v, buf
    while s < T:
        torch.maximum(a[..., s:], a[..., :-s], out=b[..., s:])
        b[..., :s] = a[..., :s]
        a, b, s = b, a, s * 2
    return a


def column_doubling(cost):
    lp = cost.neg().movedim(-1, 0).contiguous()  # (N, B, T)
    N = lp.shape[0]
    if N == 1:
        return lp[0]
    bufs = [torch.empty_like(lp[0]), torch.empty_like(lp[0])]
    L = _doubling(lp[0].clone(), bufs[0])
    for j in range(1, N - 1):
        v = bufs[1] if L is bufs[0] else bufs[0]
        torch.add(L, lp[j], out=v)
        L = _doubling(v, bufs[0] if v is bufs[1] else bufs[1])
    return L + lp[N - 1]


def column_doubling_tb(cost):
    lp = cost.neg().permute(2, 1, 0).contiguous()  # (N, T, B)
    N, T, B = lp.shape
    if N == 1:
        return lp[0].T

    def scan(v, o):
        s, a, b = 1, v, o
        while s < T:
            torch.maximum(a[s:], a[:-s], out=b[s:])
            b[:s] = a[:s]
            a, b, s = b, a, s * 2
        return a

    bufs = [torch.empty(T, B), torch.empty(T, B)]
    L = scan(lp[0].clone(), bufs[0])
    for j in range(1, N - 1):
        v = bufs[1] if L is bufs[0] else bufs[0]
        torch.add(L, lp[j], out=v)
        L = scan(v, bufs[0] if v is bufs[1] else bufs[1])
    return (L + lp[N - 1]).T


def row_scan(cost):
    lp = cost.neg()
    B, T, N = lp.shape
    if N == 1:
        return lp[..., 0]
    out, prev = [], None
    for t in range(T):
        S = lp[:, t, : N - 1].cumsum(-1)
        x = S if prev is None else (prev - S).cummax(-1).values.clamp(min=0) + S
        prev = x
        out.append(x[:, -1] + lp[:, t, N - 1])
    return torch.stack(out, -1)


def wavefront(cost):
    lp = cost.neg()
    B, T, N = lp.shape
    if N == 1:
        return lp[..., 0]
    M = N - 1
    L = torch.full((B, T, M), -math.inf)
    ninf = torch.tensor(-math.inf)
    for d in range(T + M - 1):
        ts = torch.arange(max(0, d - M + 1), min(T - 1, d) + 1)
        js = d - ts
        up = torch.where(ts >= 1, L[:, (ts - 1).clamp(min=0), js], ninf)
        left = torch.where(js >= 1, L[:, ts, (js - 1).clamp(min=0)], torch.tensor(0.0))
        L[:, ts, js] = torch.maximum(up, left + lp[:, ts, js])
    return L[:, :, M - 1] + lp[:, :, N - 1]


CANDIDATES = [column_scan, column_doubling, column_doubling_tb, row_scan, wavefront]


def _median_time(f, x, reps=5):
    f(x)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f(x)
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def main():
    check = torch.rand(3, 17, 9)
    want = column_scan(check)
    for f in CANDIDATES:
        err = (f(check) - want).abs().max().item()
        assert err < 1e-4, (f.__name__, err)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, us per rollout")
    print("| B x T x N | " + " | ".join(f.__name__ for f in CANDIDATES) + " |")
    print("|---" * (len(CANDIDATES) + 1) + "|")
    sizes = [(1, 100, 100), (256, 100, 100), (1024, 100, 100), (256, 300, 100), (64, 500, 500)]
    for B, T, N in sizes:
        cost = torch.rand(B, T, N)
        cells = []
        for f in CANDIDATES:
            if f is wavefront and B * T * N > 3e6:
                cells.append("-")
                continue
            cells.append(f"{_median_time(f, cost) / B * 1e6:.0f}")
        print(f"| {B}x{T}x{N} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
