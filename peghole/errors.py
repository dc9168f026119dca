"""One root error for everything peghole refuses; every message names the input and the fix."""


class PegholeError(Exception):
    """Root of every error peghole raises on purpose."""


class ConfigError(PegholeError):
    """A configuration value or file is invalid."""


class WorkpieceError(PegholeError):
    """A workpiece (mesh or hole annotation) is invalid."""


class SensorError(PegholeError):
    """A sensor produced unusable data (empty, NaN, out of range)."""


class PerceptionError(PegholeError):
    """Reconstruction or localization could not produce a trustworthy result."""


class RegistrationError(PerceptionError):
    """A registration did not converge or failed verification."""


class CalibrationError(PegholeError):
    """Calibration data are missing, degenerate or inconsistent."""


class ControlError(PegholeError):
    """A controller or skill hit a limit it cannot recover from."""


class RobotError(PegholeError):
    """A robot (simulated or real) refused a command or is unreachable."""


class InsertionRefused(PegholeError):
    """A hole that the peg and gripper at hand cannot insert (too deep for the grasp, a peg outside
    the gripper's range, a peg too short): refused before any motion, with the reason."""
