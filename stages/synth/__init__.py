"""Synthetic survey drives with exact ground truth, to score every stage against.

`road` is the scene model (surface, potholes, objects, truth); `cloud` samples it like a
photogrammetry or LiDAR cloud; `repeat` ages a scene into a later survey with known growth.
Rendered video/MCAP (`render`, `drive`) and stereo sign scenes (`signs`) build on `road`.
"""

from stages.synth.cloud import CloudParams, sample_cloud
from stages.synth.repeat import RepeatParams, evolve, repeat_cloud_params
from stages.synth.road import PotholeTruth, RoadParams, RoadScene, SceneObject, make_road

__all__ = ["CloudParams", "PotholeTruth", "RepeatParams", "RoadParams", "RoadScene", "SceneObject", "evolve",
           "make_road", "repeat_cloud_params", "sample_cloud"]
