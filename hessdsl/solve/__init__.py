"""Numeric methods over compiled models: drive cycles, vehicle, sizing, PMP, DP, sweeps."""
