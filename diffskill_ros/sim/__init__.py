"""Differentiable MLS-MPM dough simulator on Taichi (CPU by default)."""
