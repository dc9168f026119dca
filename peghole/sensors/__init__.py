"""Cameras: pinhole intrinsics, D435-like depth noise, ray-cast depth rendering."""
