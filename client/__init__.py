"""rbpose.client — use rbpose from your own Python code (no torch or pyrender needed).

- :class:`CameraClient` publishes frames (numpy RGB, optional depth, intrinsics, capture stamps).
- :class:`TrackerClient` starts / stops / resets tracks, lists live workers and tracks, and iterates over
  :class:`~rbpose.proto.PoseEstimate` s (blocking iterator, callback or asyncio).

Both connect with the same settings as the services (:mod:`rbpose.common.config`): peer on loopback by
default, a router's client in deployments.
"""

from rbpose.proto import PoseEstimate

from .camera import CameraClient
from .tracker import NotReachableError, TrackerClient

__all__ = ["CameraClient", "TrackerClient", "NotReachableError", "PoseEstimate"]
