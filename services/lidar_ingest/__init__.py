"""LiDAR ingest service."""
