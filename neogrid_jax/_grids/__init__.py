"""Grids: the feeder protocol, the two feeder kinds, their sources and the catalogue."""
