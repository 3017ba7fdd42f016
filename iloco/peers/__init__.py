"""What a user would pick instead of iloco, run frame to frame as its own users run it, for
the benchmarks (``bench/run.py``): Open3D's RGB-D odometry and point-to-plane ICP, KISS-ICP.

Each is an :class:`iloco.odometry.base.Odometry` over the same events as iloco's modes, so a
row's figures come from the same evaluation. Their settings, and why: ``docs/benchmarks.md``.
"""

from iloco.peers.odometry import PEERS, make_peer

__all__ = ["PEERS", "make_peer"]
