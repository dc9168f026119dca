"""Simulation: randomisers (pure functions) and, later, the one stateful MuJoCo wrapper."""
