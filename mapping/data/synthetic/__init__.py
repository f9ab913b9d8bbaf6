"""The procedural synthetic driving world: the embedded default dataset with an exact HD map.

Public API (world frame: metres, z up; ego frame: x forward, y left, z up):

    cfg = to_dataclass(composed.world, WorldConfig)      # Hydra group `world` (tiny / default / large)
    loc = build_location(cfg, index)                     # LocationScene: ground, objects, GT map
    plans = plan_trips(cfg, loc)                         # TripPlan per trip: poses, lighting, traffic
    meshes = plans[k].meshes_at(loc, i)                  # static + parked + moving objects at frame i
    cameras, lidar = make_rig(cfg), make_lidar(cfg)
    gt = gt_in_ego(loc, plans[k].ego_to_world_true[i])  # GT in the ego frame, clipped to the BEV range
    bev = world_bev_labels(loc, pose, grid)              # true 6-class BEV raster
"""

from mapping.data.synthetic.config import WorldConfig
from mapping.data.synthetic.gt import gt_in_ego, planar_pose, sample_labels, world_bev_labels
from mapping.data.synthetic.location import LocationScene, build_location, build_world
from mapping.data.synthetic.meshes import merge_meshes
from mapping.data.synthetic.rig import LidarRig, make_lidar, make_rig
from mapping.data.synthetic.trips import TripPlan, plan_trips

__all__ = [
    "WorldConfig", "LocationScene", "TripPlan", "LidarRig", "build_location", "build_world", "plan_trips",
    "make_rig", "make_lidar", "gt_in_ego", "world_bev_labels", "planar_pose", "sample_labels", "merge_meshes",
]  # fmt: skip
