"""Checks of a dual mesh: topology, point inclusion (winding numbers), conforming surfaces."""
