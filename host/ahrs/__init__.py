"""Attitude and heading estimation: quaternion utilities, measurement models, filters, metrics."""
