"""Getting demonstrations into a store: converters (MimicGen/robomimic HDF5, RoboTwin) and the store viewer."""
