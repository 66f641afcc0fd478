"""Tests of orca_torch.rewards."""
