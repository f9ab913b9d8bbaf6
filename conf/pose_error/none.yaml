# @package world.trips
# True-pose control: every trip's recorded poses are its true ones (no inter-trip alignment error).
# The world reuses the sensor files of the same world at any other level (mapping.data.simulate).
alignment_translation_std: 0.0
alignment_yaw_std: 0.0
alignment_z_std: 0.0
