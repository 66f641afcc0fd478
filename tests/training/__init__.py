"""Tests of orca_torch.training."""
