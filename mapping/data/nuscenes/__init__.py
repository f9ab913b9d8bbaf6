"""nuScenes: the adapter onto this project's records (adapter: NuScenesConfig, NuScenesAdapter), the
dataset as a DataStore (store), GT from the map expansion (maps), the format's fixed conventions
(format) and the exporter of a synthetic world in nuScenes format (export)."""
