# @package world.trips
# Several times the default, as GNSS / INS poses of drives on different days can be: per trip 0.6 m
# per horizontal axis, 1 deg of yaw and 0.15 m of height.
alignment_translation_std: 0.6
alignment_yaw_std: 1.0
alignment_z_std: 0.15
