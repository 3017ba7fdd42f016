"""Live viewers of a running SLAM (rerun): see :mod:`iloco.viz.rerun_sink`.

Imported lazily: rerun-sdk is the ``viewer`` extra.
"""
