"""Camera calibration: targets, rendered target images for simulation, intrinsics, hand–eye
AX = XB with the leave-one-out data filtering of seed 002, pose plans, simulated sessions and
calibration files.

The cycle needs only ``load_calibration(path)`` → ``Calibration`` with ``.T_flange_cam`` (eye-in-
hand) or ``.T_base_cam`` (eye-to-hand), ``.intrinsics`` and ``.dist``.
"""

__all__ = ["Calibration", "load_calibration", "save_calibration"]


def __getattr__(name: str):
    """Lazy re-exports, so ``peghole --help`` does not pay for OpenCV and SciPy."""
    if name in __all__:
        from peghole.calibration import io

        return getattr(io, name)
    raise AttributeError(name)
