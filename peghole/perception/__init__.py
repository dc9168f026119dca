"""Perception stages, one module each: scan plan, preprocess, reconstruct, localize, hole
measurement; ``pipeline`` chains them for a list of depth views."""
