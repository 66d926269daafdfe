"""Monocular keyframe SLAM after ORB-SLAM2: tracking, local mapping, relocalisation."""

from .settings import Settings
from .system import System, TrackResult

__all__ = ["Settings", "System", "TrackResult"]
