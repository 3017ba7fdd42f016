"""iloco: real-time visual-inertial SLAM for LiDAR iPhones."""

__version__ = "0.1.0"

__all__ = ["__version__", "live"]


def __getattr__(name: str):
    # ``for estimate in iloco.live(): ...`` without making every ``import iloco.x`` pay for
    # the server, the SLAM and GTSAM.
    if name == "live":
        from iloco.realtime import live

        return live
    raise AttributeError(f"module 'iloco' has no attribute {name!r}")
