"""What ORCA's backward keeps: the bytes autograd saves between forward and backward.

    python benchmarks/orca_backward_memory.py > benchmarks/results/orca_backward_memory.md

For each size and path (native C kernels, torch column scan; hard and smooth, float32 log
rewards) the tensors autograd saves (``torch.autograd.graph.saved_tensors_hooks``) are
summed by storage, leaving out the cost tensor itself (the caller holds it anyway), and
reported in bytes per cost entry. The target (issue 11) is the cost plus at most one byte
per entry. The count is exact and does not depend on the machine; the gradient of the cost
(one float per entry) is the backward's output, not kept memory, and is not counted.
"""

from __future__ import annotations

import torch

from orca_torch.functional import orca_rewards

SIZES = [(1, 125, 50), (8, 125, 50), (256, 100, 100), (64, 500, 500)]
PATHS = [("native", 0.0), ("native", 0.1), ("torch", 0.0), ("torch", 0.1)]


def saved_bytes(B: int, T: int, N: int, backend: str, smooth: float) -> int:
    cost = torch.rand(B, T, N, requires_grad=True)
    saved: dict[int, int] = {}

    def pack(x):
        st = x.untyped_storage()
        if st.data_ptr() != cost.untyped_storage().data_ptr():
            saved[st.data_ptr()] = st.nbytes()
        return x

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda x: x):
        r = orca_rewards(cost, backend=backend, smooth=smooth, log=True)
    r.sum().backward()
    return sum(saved.values())


def main() -> None:
    print("| B x T x N | path | saved beyond the cost | bytes per cost entry | target (<= 1) |")
    print("|---|---|---|---|---|")
    for B, T, N in SIZES:
        for backend, smooth in PATHS:
            if backend == "torch" and B * T * N > 256 * 100 * 100 and smooth:
                continue  # (slow: 500 scans with autograd)
            b = saved_bytes(B, T, N, backend, smooth)
            per = b / (B * T * N)
            name = f"{backend} {'smooth' if smooth else 'hard'}"
            ok = "yes" if per <= 1.0 else "no"
            print(f"| {B}x{T}x{N} | {name} | {b / 2**20:.2f} MiB | {per:.3f} | {ok} |")


if __name__ == "__main__":
    main()
