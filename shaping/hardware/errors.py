"""The hardware side's one error type."""


class HardwareError(RuntimeError):
    """The robot or the camera cannot be reached, or gave nothing usable."""
