"""Synthetic survey drives with exact ground truth (issue 3).

`road` is the scene model (surface, potholes, objects, truth); `cloud` samples it like a
photogrammetry or LiDAR cloud; `repeat` ages a scene into a later survey with known growth.
Rendered video/MCAP (`render`, `drive`) and stereo sign scenes (`signs`) build on `road`.
"""

from stages.synth.road import PotholeTruth, RoadParams, RoadScene, SceneObject, make_road

__all__ = ["PotholeTruth", "RoadParams", "RoadScene", "SceneObject", "make_road"]
