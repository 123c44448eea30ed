"""Mesh files written from whole arrays."""
