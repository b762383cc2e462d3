"""Readers of users' files: point clouds and meshes (:mod:`.pointclouds`), images."""
