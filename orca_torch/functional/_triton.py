"""Triton kernels for ORCA on CUDA (not written yet: :func:`available` is False)."""


def available() -> bool:
    return False


def unavailable_reason() -> str:
    return "the Triton kernels are not written yet"
