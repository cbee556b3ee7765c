"""Plots from flight logs (matplotlib, Agg backend: no display needed)."""
