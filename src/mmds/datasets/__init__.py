"""Datasets: LeRobot v3 + ROS 2 MCAP writers, the raw-event sidecar, collection, inspection.

Never import this package as a top-level ``datasets`` (that name is Hugging Face's).
"""
