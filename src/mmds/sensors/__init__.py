"""Simulated sensors: the event camera, its tensor representations, and the RGB / depth sensor models."""

from mmds.sensors.events import EVENT_DTYPE, EVENT_PRESETS, EventConfig, EventSimulator, event_config, luminance
from mmds.sensors.imaging import DepthSensor, RGBSensor
from mmds.sensors.representations import REPRESENTATIONS, event_frame, voxel_grid

__all__ = [
    "EVENT_DTYPE",
    "EVENT_PRESETS",
    "REPRESENTATIONS",
    "DepthSensor",
    "EventConfig",
    "EventSimulator",
    "RGBSensor",
    "event_config",
    "event_frame",
    "luminance",
    "voxel_grid",
]
