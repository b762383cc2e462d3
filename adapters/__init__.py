"""Adapters that attach a denoising head to a host matcher."""
