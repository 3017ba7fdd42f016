"""The iLoco paper's published pipeline, re-implemented as it describes it: a baseline
(``iloco run --mode paper``) to measure iloco against, not a part of iloco's own SLAM."""

from iloco.paper.pipeline import PaperSlam

__all__ = ["PaperSlam"]
