# @package world.trips
# The world schema's level (today's default world): per trip 0.2 m per horizontal axis, 0.3 deg of yaw.
alignment_translation_std: 0.2
alignment_yaw_std: 0.3
alignment_z_std: 0.0
