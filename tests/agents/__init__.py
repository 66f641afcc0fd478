"""Tests of orca_torch.agents."""
