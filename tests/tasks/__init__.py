"""Tests of orca_torch.tasks."""
