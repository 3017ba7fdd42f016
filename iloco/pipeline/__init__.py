"""What runs around the estimator: reading and preparing frames ahead on a worker thread."""

from iloco.pipeline.prefetch import PrefetchStats, PreparedFrames, prefetched

__all__ = ["PrefetchStats", "PreparedFrames", "prefetched"]
