"""Tests of orca_torch.functional."""
